//! Ability weightings λ (Sec. 4.2): MKRW and the ablation alternatives.
//!
//! Each returns one weight per enabled ability, in [`super::KdConfig::enabled_abilities`]
//! order; build a `[M]` tensor from them for [`super::combine`].

use candle::backprop::GradStore;
use candle::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::model::Ability;

/// MKRW: λ = K·softmax(λ̃/τ_w) with λ̃ ~ N(0, 1)^M drawn from `rng`. Call once per step. The λ
/// sum to K and each has expectation K/M.
pub fn mkrw_weights(m: usize, k: f64, temperature: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let raw: Vec<f64> = (0..m)
        .map(|_| StandardNormal.sample(rng))
        .map(|x: f64| x / temperature)
        .collect();
    let max = raw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let exps: Vec<f64> = raw.iter().map(|x| (x - max).exp()).collect();
    let sum: f64 = exps.iter().sum();
    exps.iter().map(|e| (k * e / sum) as f32).collect()
}

/// One λ per decision over all five abilities, each row in [`Ability::ALL`] order: how the
/// public code (VLN-MAGIC) draws MKRW's weights, a new draw at every decision step whatever
/// abilities are enabled ([`super::MkrwDraw::PerDecision`]). Rows sum to K.
pub fn mkrw_decision_weights(
    decisions: usize,
    k: f64,
    temperature: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<[f32; 5]> {
    (0..decisions)
        .map(|_| {
            let row = mkrw_weights(Ability::ALL.len(), k, temperature, rng);
            [row[0], row[1], row[2], row[3], row[4]]
        })
        .collect()
}

/// `equal`: λ = 1 for every ability.
pub fn equal_weights(m: usize) -> Vec<f32> {
    vec![1.0; m]
}

/// `grad-adjust`: λ_i ∝ 1/g_i, normalised so Σλ = M, where g_i is the gradient norm that
/// ability i's own loss produces at its module's last layer.
///
/// How the caller obtains `g_i`: build the step's graph once, then for each ability call
/// `mean_n(γ_n·L_{i,n}).backward()` (candle keeps the graph, so several backward passes over
/// it are fine) and take [`grad_norm`] over the variables of that module's last layer — e.g. the
/// student `VarMap` entries starting with `text.encoder.layer.{last}.` (for the decision
/// ability: `decision.`). Using the previous step's norms (one step stale) is acceptable when the
/// M extra backward passes are too costly. Abilities whose norm is not finite or ≤ 1e-12
/// (no gradient) get the neutral weight 1 and the others share the remaining M − #neutral.
pub fn grad_adjust_weights(norms: &[f32]) -> Vec<f32> {
    let ok = |g: f32| g.is_finite() && g > 1e-12;
    let inv_sum: f64 = norms
        .iter()
        .filter(|&&g| ok(g))
        .map(|&g| 1.0 / g as f64)
        .sum();
    let n_ok = norms.iter().filter(|&&g| ok(g)).count() as f64;
    norms
        .iter()
        .map(|&g| {
            if ok(g) {
                (n_ok / g as f64 / inv_sum) as f32
            } else {
                1.0
            }
        })
        .collect()
}

/// The L2 norm of the gradients of `tensors` in `grads` (tensors without a gradient count 0).
pub fn grad_norm(grads: &GradStore, tensors: &[Tensor]) -> Result<f32> {
    let mut sq = 0f64;
    for t in tensors {
        if let Some(g) = grads.get(t) {
            sq += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    Ok(sq.sqrt() as f32)
}

/// Σ|g| over `t`'s gradient in `grads`, `None` when `t` got none: what the checks that every
/// trainable variable learns (issue 2's rule for every model test) look at.
pub fn grad_abs_sum(grads: &GradStore, t: &Tensor) -> Result<Option<f32>> {
    grads
        .get(t)
        .map(|g| g.abs()?.sum_all()?.to_scalar::<f32>())
        .transpose()
}

/// `learned`: λ = K·softmax(θ) with trainable logits θ `[M]` (initialised to 0, so λ starts at
/// K/M). θ is created in `vb` as `kd_weights.logits`; like the projections it is a training-only
/// parameter (use the KD `VarMap`, not the student's) and must be given to the optimizer. Note
/// that minimising the loss moves weight toward the abilities with the smallest losses; the sum
/// stays K.
#[derive(Debug, Clone)]
pub struct LearnedWeights {
    logits: Tensor,
    k: f64,
}

impl LearnedWeights {
    pub fn new(vb: VarBuilder, m: usize, k: f64) -> Result<Self> {
        let logits = vb
            .pp("kd_weights")
            .get_with_hints(m, "logits", Init::Const(0.0))?;
        Ok(Self { logits, k })
    }

    /// θ, the trainable tensor (its gradient is `grads.get(self.logits())`).
    pub fn logits(&self) -> &Tensor {
        &self.logits
    }

    /// λ `[M]`, with gradient to θ.
    pub fn weights(&self) -> Result<Tensor> {
        candle_nn::ops::softmax(&self.logits, D::Minus1)? * self.k
    }
}
