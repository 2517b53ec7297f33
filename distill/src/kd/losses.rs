//! MAKD losses (Sec. 4.1, Eqs. attn/feat/kd), each per sample `[B]`, padding masked out.

use candle::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::{AttentionMaps, KdConfig, KdNormalisation};
use crate::model::{Ability, AbilityKnowledge, MetaKnowledge, MASKED_LOGIT};

/// Variable-name prefix of the student→teacher projections: `kd_proj.{ability}.weight|bias`.
pub const PROJECTION_PREFIX: &str = "kd_proj";

/// Per sample `[B]`: Σ over the first `h = min(H_s, H_t)` heads and the valid (query, key)
/// pairs of (A_S − A_T)², and the number of entries summed (h · n_queries · n_keys), as f32.
/// `student` is `[B, H_s, Q, K]`, `teacher` `[B, H_t, Q, K]`; `query_mask` `[B, Q]` and
/// `key_mask` `[B, K]` (u8, 1 = real). The teacher is detached.
fn attention_squares(
    student: &Tensor,
    teacher: &Tensor,
    query_mask: &Tensor,
    key_mask: &Tensor,
) -> Result<(Tensor, Tensor, usize)> {
    let teacher = teacher.detach();
    let h = student.dim(1)?.min(teacher.dim(1)?);
    let s = student.narrow(1, 0, h)?;
    let t = teacher.narrow(1, 0, h)?.to_dtype(s.dtype())?;
    let q = query_mask.to_dtype(s.dtype())?;
    let k = key_mask.to_dtype(s.dtype())?;
    let pair = q.unsqueeze(2)?.broadcast_mul(&k.unsqueeze(1)?)?; // [B, Q, K]
    let sq = (s - t)?.sqr()?.broadcast_mul(&pair.unsqueeze(1)?)?; // [B, h, Q, K]
    let sum = sq.flatten_from(1)?.sum(1)?;
    let entries = (pair.flatten_from(1)?.sum(1)? * h as f64)?;
    Ok((sum, entries, h))
}

/// L_attn per sample `[B]` of one encoder's last layer (Eq. attn): the squared differences of
/// the self-attention probabilities over valid query × key pairs and, for the cross-modal
/// encoders with [`AttentionMaps::SelfAndCross`], of the cross-attention to the instruction's
/// valid words too (the public code concatenates the two maps). Heads are cut to
/// `h = min(H_s, H_t)`. With [`KdNormalisation::Sum`] the squares are summed and divided by `h`
/// (the paper's 1/(N·H)·Σ_n Σ_h, the mean over samples taken later); with
/// [`KdNormalisation::Mean`] they are averaged over every entry compared (0 without any).
pub fn attention_loss(
    student: &AbilityKnowledge,
    teacher: &AbilityKnowledge,
    maps: AttentionMaps,
    normalisation: KdNormalisation,
) -> Result<Tensor> {
    let (mut sum, mut entries, h) =
        attention_squares(&student.attn, &teacher.attn, &student.mask, &student.mask)?;
    if maps == AttentionMaps::SelfAndCross {
        if let (Some(s), Some(t)) = (&student.cross_attn, &teacher.cross_attn) {
            let (cross, cross_entries, _) =
                attention_squares(&s.probs, &t.probs, &student.mask, &s.text_mask)?;
            sum = (sum + cross)?;
            entries = (entries + cross_entries)?;
        }
    }
    match normalisation {
        KdNormalisation::Sum => sum / h as f64,
        KdNormalisation::Mean => sum / entries.maximum(1.0)?,
    }
}

/// Which side of L_feat a projection maps into the other's width.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProjectionSide {
    /// The learner's own features, FT·W + b, into its partner's width (S2, S4, S3's student
    /// and, with `kd.s3_teacher_features = "own-projection"`, S3's teacher); the gradient
    /// reaches the features and the projection.
    Learner,
    /// The partner's features into the learner's width, detached: S3's teacher against the
    /// student's own projection of its features (the public code projects small to large).
    Partner,
}

/// L_feat per sample `[B]` (Eq. feat): the squared differences between the learner's and the
/// partner's features (`[B, T, d]` each), one of them projected into the other's width by
/// `proj` as `side` says, over the valid tokens of `mask` `[B, T]`, summed
/// ([`KdNormalisation::Sum`], the paper's) or averaged over the n_valid · d entries
/// ([`KdNormalisation::Mean`], d the compared width). The partner is detached (its projection
/// too); the gradient reaches the learner's features and, on its side, the projection.
pub fn feature_loss(
    learner: &Tensor,
    partner: &Tensor,
    mask: &Tensor,
    proj: &Linear,
    side: ProjectionSide,
    normalisation: KdNormalisation,
) -> Result<Tensor> {
    let (mine, target) = match side {
        ProjectionSide::Learner => (proj.forward(learner)?, partner.detach()),
        ProjectionSide::Partner => (learner.clone(), proj.forward(&partner.detach())?.detach()),
    };
    let target = target.to_dtype(mine.dtype())?;
    let d = target.dim(D::Minus1)?;
    let m = mask.to_dtype(mine.dtype())?;
    let sq = (mine - target)?.sqr()?.sum(D::Minus1)?; // [B, T]
    let num = (sq * &m)?.sum(1)?;
    match normalisation {
        KdNormalisation::Sum => Ok(num),
        KdNormalisation::Mean => num / (m.sum(1)? * d as f64)?.maximum(1.0)?,
    }
}

/// Per-sample behaviour distillation KL(softmax(T/τ) ‖ softmax(S/τ))·τ² over the valid
/// candidates of `mask` `[B, C]` (u8): invalid candidates are removed from both distributions,
/// whatever their logits. Returns `[B]`; 0 when the valid logits agree. The teacher is detached.
pub fn behaviour_kl(student: &Tensor, teacher: &Tensor, mask: &Tensor, tau: f64) -> Result<Tensor> {
    let teacher = teacher.detach().to_dtype(student.dtype())?;
    let neg =
        Tensor::full(MASKED_LOGIT, student.shape(), student.device())?.to_dtype(student.dtype())?;
    let s = mask.where_cond(&(student / tau)?, &neg)?;
    let t = mask.where_cond(&(teacher / tau)?, &neg)?;
    let log_t = candle_nn::ops::log_softmax(&t, D::Minus1)?;
    let log_s = candle_nn::ops::log_softmax(&s, D::Minus1)?;
    let term = (log_t.exp()? * (&log_t - log_s)?)?;
    let term = mask.where_cond(&term, &term.zeros_like()?)?;
    term.sum(D::Minus1)? * (tau * tau)
}

/// The learned student→teacher projections (W_s, b_s) of the feature loss, one
/// `candle_nn::Linear` per encoder ability, named `kd_proj.{ability}.{weight,bias}`.
///
/// **Training-only parameters.** Build them in their own `VarMap` (not the student's) and give
/// that map's variables to the optimizer alongside the student's. They are not part of the
/// model: its checkpoint carries them beside its variables, under `aux.`, only so that S3 can
/// continue them (`train::checkpoint::save_model_carrying`), and loading the model ignores them.
#[derive(Debug, Clone)]
pub struct KdProjections {
    layers: Vec<(Ability, Linear)>,
    side: ProjectionSide,
}

impl KdProjections {
    /// Projections `student_hidden → teacher_hidden` for each of `abilities` (the decision ability
    /// is skipped), read from / created in `vb` under [`PROJECTION_PREFIX`]. Fresh variables get
    /// candle's default initialisation; prefer [`Self::seeded`] for reproducible runs.
    pub fn new(
        vb: VarBuilder,
        abilities: &[Ability],
        student_hidden: usize,
        teacher_hidden: usize,
    ) -> Result<Self> {
        let vb = vb.pp(PROJECTION_PREFIX);
        let mut layers = Vec::new();
        for &a in abilities {
            if a == Ability::Decision {
                continue;
            }
            let lin = candle_nn::linear(student_hidden, teacher_hidden, vb.pp(a.name()))?;
            layers.push((a, lin));
        }
        Ok(Self {
            layers,
            side: ProjectionSide::Learner,
        })
    }

    /// Like [`Self::new`] in `varmap` (f32 on `device`), then initialises every `kd_proj.*`
    /// variable from a `ChaCha8Rng` seeded with `seed` (weights N(0, 0.02²), biases 0), so
    /// candle's own RNG is never used.
    pub fn seeded(
        varmap: &VarMap,
        abilities: &[Ability],
        student_hidden: usize,
        teacher_hidden: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let vb = VarBuilder::from_varmap(varmap, DType::F32, device);
        let this = Self::new(vb, abilities, student_hidden, teacher_hidden)?;
        let data = varmap.data().lock().expect("varmap lock poisoned");
        let mut names: Vec<&String> = data
            .keys()
            .filter(|n| n.starts_with(&format!("{PROJECTION_PREFIX}.")))
            .collect();
        names.sort();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0f32, 0.02).expect("valid normal");
        for name in names {
            let var = &data[name];
            let n = var.elem_count();
            let values: Vec<f32> = if name.ends_with(".bias") {
                vec![0.0; n]
            } else {
                (0..n).map(|_| normal.sample(&mut rng)).collect()
            };
            let t = Tensor::from_vec(values, var.shape(), var.device())?.to_dtype(var.dtype())?;
            var.set(&t)?;
        }
        drop(data);
        Ok(this)
    }

    /// The same projections (shared variables) used by the partner of their owner: S3's
    /// teacher, which compares its features with the student's projected ones.
    pub fn for_partner(&self) -> Self {
        Self {
            layers: self.layers.clone(),
            side: ProjectionSide::Partner,
        }
    }

    /// Which side of L_feat they project.
    pub fn side(&self) -> ProjectionSide {
        self.side
    }

    /// The projection of `ability`, if it has one.
    pub fn get(&self, ability: Ability) -> Option<&Linear> {
        self.layers
            .iter()
            .find(|(a, _)| *a == ability)
            .map(|(_, l)| l)
    }
}

/// The MAKD loss of every enabled ability of `cfg`, per sample: for an encoder ability the sum
/// of its enabled kinds ([`attention_loss`], [`feature_loss`]), for the decision ability
/// [`behaviour_kl`] with `cfg.tau`. Masks are the student's (same trajectory as the teacher's).
/// The order is [`KdConfig::enabled_abilities`], the order λ must follow.
pub fn makd_losses(
    cfg: &KdConfig,
    student: &MetaKnowledge,
    teacher: &MetaKnowledge,
    proj: &KdProjections,
) -> Result<Vec<(Ability, Tensor)>> {
    let mut out = Vec::new();
    for ability in cfg.enabled_abilities() {
        let loss = match (student.encoder(ability), teacher.encoder(ability)) {
            (Some(s), Some(t)) => {
                let mut loss: Option<Tensor> = None;
                if cfg.kinds.attn {
                    loss = Some(attention_loss(s, t, cfg.attn_maps, cfg.normalisation)?);
                }
                if cfg.kinds.feat {
                    let p = proj.get(ability).ok_or_else(|| {
                        candle::Error::Msg(format!("no kd projection for {}", ability.name()))
                    })?;
                    let side = proj.side();
                    let mut f =
                        feature_loss(&s.hidden, &t.hidden, &s.mask, p, side, cfg.normalisation)?;
                    if let (true, Some(sp), Some(tp)) = (cfg.visual_pooled, &s.pooled, &t.pooled) {
                        // The pooled panorama as one more token, and the two terms halved.
                        let one = Tensor::ones((sp.dim(0)?, 1), DType::U8, sp.device())?;
                        let pooled = feature_loss(
                            &sp.unsqueeze(1)?,
                            &tp.unsqueeze(1)?,
                            &one,
                            p,
                            side,
                            cfg.normalisation,
                        )?;
                        f = ((f + pooled)? * 0.5)?;
                    }
                    loss = Some(match loss {
                        Some(l) => (l + f)?,
                        None => f,
                    });
                }
                match loss {
                    Some(l) => l,
                    None => continue,
                }
            }
            _ => {
                if !cfg.kinds.logits {
                    continue;
                }
                behaviour_kl(
                    &student.decision.logits,
                    &teacher.decision.logits,
                    &student.decision.mask,
                    cfg.tau,
                )?
            }
        };
        out.push((ability, loss));
    }
    Ok(out)
}
