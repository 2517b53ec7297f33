//! Distillation objectives of the paper's Sec. 4.1–4.3: MAKD losses per meta-ability and kind,
//! the ability weightings (MKRW and the ablation alternatives), MKTD sample weights, and the
//! combinator that turns them into the student loss
//!
//! ```text
//! L = α · Σ_i λ_i · mean_n(γ_n · L_{i,n}) + (1 − α) · CE
//! ```
//!
//! Every loss returns a per-sample vector `[B]` so MKTD can weigh samples. Teacher tensors are
//! detached inside each function; gradients flow only into the student's tensors and the
//! training-only projections ([`KdProjections`]), which live in their own `VarMap`, outside the
//! student's variables.

mod losses;
mod mktd;
mod weighting;

#[cfg(test)]
mod tests;

pub use icod_api::kd::{
    AbilitySwitches, AttentionMaps, KdConfig, KdConfigError, KdNormalisation, KindSwitches,
    MkrwDraw, S3Projections, SamplingLeader, TeacherFeatures, Weighting,
};
pub use losses::{
    attention_loss, behaviour_kl, feature_loss, makd_losses, KdProjections, ProjectionSide,
    PROJECTION_PREFIX,
};
pub use mktd::mktd_gamma;
pub use weighting::{
    equal_weights, grad_abs_sum, grad_adjust_weights, grad_norm, mkrw_decision_weights,
    mkrw_weights, LearnedWeights,
};

use candle::{Result, Tensor};

use crate::model::Ability;

/// The student loss and its parts, for the optimizer and for logging.
#[derive(Debug, Clone)]
pub struct KdTotal {
    /// α·Σ_i λ_i·mean_n(γ_n·L_{i,n}) + (1−α)·CE, a scalar with gradient.
    pub total: Tensor,
    /// Σ_i λ_i·mean_n(γ_n·L_{i,n}) (before α).
    pub kd: f32,
    /// The cross-entropy term (before 1 − α).
    pub ce: f32,
    /// Per ability: mean_n(γ_n·L_{i,n}), unweighted by λ and α.
    pub components: Vec<(Ability, f32)>,
    /// The λ used, in the order of `components`.
    pub lambda: Vec<f32>,
}

/// Combines per-ability per-sample KD losses with the ability weights `lambda` (`[M]`, one per
/// entry of `per_ability`, e.g. from [`mkrw_weights`] or [`LearnedWeights::weights`]), the
/// MKTD sample weights `gamma` (`[B]`, see [`mktd_gamma`]) and the student's cross-entropy `ce`
/// (a scalar) into the student loss.
///
/// The mean over samples is over all `B` rows: pass only the active rows of a batch. With no
/// abilities (`per_ability` empty) the KD term is 0.
pub fn combine(
    per_ability: &[(Ability, Tensor)],
    lambda: &Tensor,
    gamma: &Tensor,
    ce: &Tensor,
    alpha: f64,
) -> Result<KdTotal> {
    let m = per_ability.len();
    let lambda_dims = lambda.dims1()?;
    if lambda_dims != m {
        candle::bail!("combine: {m} abilities but {lambda_dims} weights");
    }
    let ce = ce.flatten_all()?.sum_all()?;
    let gamma = gamma.detach();
    let mut components = Vec::with_capacity(m);
    let mut kd: Option<Tensor> = None;
    for (i, (ability, loss)) in per_ability.iter().enumerate() {
        let weighted = (loss * &gamma)?.mean_all()?;
        components.push((*ability, weighted.to_scalar::<f32>()?));
        let term = (&weighted * lambda.get(i)?)?;
        kd = Some(match kd {
            Some(acc) => (acc + term)?,
            None => term,
        });
    }
    let kd = match kd {
        Some(kd) => kd,
        None => ce.zeros_like()?,
    };
    let total = ((&kd * alpha)? + (&ce * (1.0 - alpha))?)?;
    Ok(KdTotal {
        kd: kd.to_scalar::<f32>()?,
        ce: ce.to_scalar::<f32>()?,
        total,
        components,
        lambda: lambda.to_vec1::<f32>()?,
    })
}
