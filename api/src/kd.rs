//! What to distil and how to weigh it; every knob of Sec. 4.1–4.3 (the `[kd]` table of a chain
//! spec), and the five meta-abilities it switches.

use serde::{Deserialize, Serialize};

/// The five meta-abilities of Sec. 3.2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Ability {
    Text,
    Visual,
    Local,
    Global,
    Decision,
}

impl Ability {
    pub const ALL: [Ability; 5] = [
        Ability::Text,
        Ability::Visual,
        Ability::Local,
        Ability::Global,
        Ability::Decision,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Ability::Text => "text",
            Ability::Visual => "visual",
            Ability::Local => "local",
            Ability::Global => "global",
            Ability::Decision => "decision",
        }
    }

    /// Its position in [`Ability::ALL`] (the order of per-decision λ rows).
    pub fn index(self) -> usize {
        self as usize
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.name() == name)
    }
}

/// Which meta-abilities are distilled (Table 4 ablations switch these).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AbilitySwitches {
    pub text: bool,
    pub visual: bool,
    pub local: bool,
    pub global: bool,
    pub decision: bool,
}

impl Default for AbilitySwitches {
    fn default() -> Self {
        Self {
            text: true,
            visual: true,
            local: true,
            global: true,
            decision: true,
        }
    }
}

impl AbilitySwitches {
    pub fn get(&self, ability: Ability) -> bool {
        match ability {
            Ability::Text => self.text,
            Ability::Visual => self.visual,
            Ability::Local => self.local,
            Ability::Global => self.global,
            Ability::Decision => self.decision,
        }
    }
}

/// Which kinds of meta-knowledge are compared: attention probabilities and features for the
/// four encoder abilities, logits for the decision ability.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KindSwitches {
    pub attn: bool,
    pub feat: bool,
    pub logits: bool,
}

impl Default for KindSwitches {
    fn default() -> Self {
        Self {
            attn: true,
            feat: true,
            logits: true,
        }
    }
}

/// Which model leads S3's sampling rollouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SamplingLeader {
    /// The student, every iteration (the public code).
    #[default]
    Student,
    /// The student on even iterations and the teacher on odd ones, so each model also sees the
    /// states its own mistakes lead to (icod before issue 17).
    Alternate,
}

/// Where S3's student starts its KD projections (its width → the teacher's, Sec. 4.1 W_s, b_s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum S3Projections {
    /// The ones it learned in the S2 (or S4) stage that trained it, which ride along in its
    /// checkpoint: in the public code they are parameters of the model itself.
    #[default]
    Carried,
    /// New ones from the stage seed (icod before issue 17).
    Fresh,
}

/// What S3's teacher compares its features with when it learns from the student (L_S3^T).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TeacherFeatures {
    /// Its own features against the student's mapped up to its width by the student's
    /// projection, detached: the public code always projects small to large.
    #[default]
    StudentProjected,
    /// Its own features mapped down to the student's width by a projection of its own (icod
    /// before issue 17).
    OwnProjection,
}

/// When MKRW draws its weights λ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum MkrwDraw {
    /// A new λ at every decision, over all five abilities (a disabled ability's weight is drawn
    /// and its term absent), one λ for both models of S3: the public code (VLN-MAGIC).
    #[default]
    PerDecision,
    /// One λ per iteration and learner, over the enabled abilities only (icod before issue 17).
    PerIteration,
}

/// Which attention maps L_attn compares for the cross-modal (local, global) encoders.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum AttentionMaps {
    /// Self-attention and the cross-attention to the instruction, as one map (the public code
    /// concatenates them).
    #[default]
    SelfAndCross,
    /// Self-attention only (icod before issue 17).
    SelfOnly,
}

/// How L_attn and L_feat are normalised per sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum KdNormalisation {
    /// The paper's Eqs. attn and feat (and the public S2 script): squared differences summed
    /// over entries (attention also divided by the heads); samples are averaged later.
    #[default]
    Sum,
    /// Averaged over the entries compared (icod before issue 17): every term is O(1) whatever
    /// the sequence length and width, which changes what α = 0.5 balances.
    Mean,
}

/// How the per-ability losses are weighed (Sec. 4.2 and its ablation alternatives).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Weighting {
    /// MKRW: λ = K·softmax(λ̃/τ_w), λ̃ ~ N(0, 1)^M every step.
    #[default]
    Mkrw,
    /// λ = 1 for every ability.
    Equal,
    /// λ = K·softmax(θ) with trainable θ (`icod_distill::kd::LearnedWeights`).
    Learned,
    /// λ_i ∝ 1/‖∇ at ability i's last layer‖, normalised to sum to M.
    GradAdjust,
}

/// The distillation configuration (MAKD + MKRW + MKTD).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KdConfig {
    pub abilities: AbilitySwitches,
    pub kinds: KindSwitches,
    /// α: L = α·KD + (1−α)·CE; the student's α_s in S3.
    pub alpha: f64,
    /// α_t, the teacher's balance when it learns from the student in S3 (Sec. 4.4: L_S3^T);
    /// absent = `alpha`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha_teacher: Option<f64>,
    /// Which model leads S3's sampling rollouts.
    pub s3_sampling_leader: SamplingLeader,
    /// Where S3's student starts its KD projections.
    pub s3_projections: S3Projections,
    /// What S3's teacher compares its features with.
    pub s3_teacher_features: TeacherFeatures,
    /// τ of the behaviour KL.
    pub tau: f64,
    pub weighting: Weighting,
    /// K of MKRW (and of `learned`): the λ sum to K.
    pub mkrw_k: f64,
    /// τ_w of MKRW.
    pub mkrw_temperature: f64,
    /// When MKRW draws λ.
    pub mkrw_draw: MkrwDraw,
    /// β of MKTD; 0 turns MKTD off (γ = 1).
    pub beta: f64,
    /// Which attention maps L_attn compares for the local and global encoders.
    pub attn_maps: AttentionMaps,
    /// How L_attn and L_feat are normalised.
    pub normalisation: KdNormalisation,
    /// How they are normalised in S3 (L_S3^T and L_S3^S); absent = `normalisation`, as the
    /// paper writes both. The public ICoD script averages there (`mean`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub s3_normalisation: Option<KdNormalisation>,
    /// Whether the visual ability's L_feat also compares the GAA-pooled panorama, averaged
    /// with the per-view term (VLN-MAGIC distils both, each halved); `false` = per view only.
    pub visual_pooled: bool,
    /// Whether a rollout's weight (`teacher_forcing_weight`, `sample_weight`) also multiplies
    /// its KD terms. `false`, the paper's L_S2 = α·KD + (1−α)·CE (Sec. 4.4) with the weights on
    /// the imitation loss only, as the public code (VLN-MAGIC) does; `true` = icod before
    /// issue 17, which scaled the whole rollout loss.
    pub kd_takes_rollout_weight: bool,
}

impl Default for KdConfig {
    fn default() -> Self {
        Self {
            abilities: AbilitySwitches::default(),
            kinds: KindSwitches::default(),
            alpha: 0.5,
            alpha_teacher: None,
            s3_sampling_leader: SamplingLeader::Student,
            s3_projections: S3Projections::Carried,
            s3_teacher_features: TeacherFeatures::StudentProjected,
            tau: 2.0,
            weighting: Weighting::Mkrw,
            mkrw_k: 5.0,
            mkrw_temperature: 4.0,
            mkrw_draw: MkrwDraw::PerDecision,
            beta: 0.7,
            attn_maps: AttentionMaps::SelfAndCross,
            normalisation: KdNormalisation::Sum,
            s3_normalisation: None,
            visual_pooled: true,
            kd_takes_rollout_weight: false,
        }
    }
}

/// An invalid [`KdConfig`]; `field` is the dotted name of the offending field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("kd config field `{field}`: {reason}")]
pub struct KdConfigError {
    pub field: &'static str,
    pub reason: String,
}

impl KdConfigError {
    pub fn field(&self) -> &'static str {
        self.field
    }
}

fn check(ok: bool, field: &'static str, reason: impl Into<String>) -> Result<(), KdConfigError> {
    if ok {
        Ok(())
    } else {
        Err(KdConfigError {
            field,
            reason: reason.into(),
        })
    }
}

impl KdConfig {
    pub fn validate(&self) -> Result<(), KdConfigError> {
        let a = self.alpha;
        check(
            a.is_finite() && (0.0..=1.0).contains(&a),
            "alpha",
            format!("{a} is not in [0, 1]"),
        )?;
        if let Some(a) = self.alpha_teacher {
            check(
                a.is_finite() && (0.0..=1.0).contains(&a),
                "alpha_teacher",
                format!("{a} is not in [0, 1]"),
            )?;
        }
        check(
            self.tau.is_finite() && self.tau > 0.0,
            "tau",
            format!("{} is not > 0", self.tau),
        )?;
        check(
            self.mkrw_k.is_finite() && self.mkrw_k > 0.0,
            "mkrw_k",
            format!("{} is not > 0", self.mkrw_k),
        )?;
        check(
            self.mkrw_temperature.is_finite() && self.mkrw_temperature > 0.0,
            "mkrw_temperature",
            format!("{} is not > 0", self.mkrw_temperature),
        )?;
        check(
            self.beta.is_finite() && self.beta >= 0.0,
            "beta",
            format!("{} is not >= 0", self.beta),
        )?;
        let encoders_on = [
            Ability::Text,
            Ability::Visual,
            Ability::Local,
            Ability::Global,
        ]
        .iter()
        .any(|&ab| self.abilities.get(ab));
        check(
            !encoders_on || self.kinds.attn || self.kinds.feat,
            "kinds",
            "an encoder ability is enabled but both `attn` and `feat` are off",
        )?;
        check(
            !self.abilities.decision || self.kinds.logits,
            "kinds.logits",
            "the decision ability is enabled but `logits` is off",
        )?;
        Ok(())
    }

    /// The M enabled abilities, in [`Ability::ALL`] order; λ has one entry per element.
    pub fn enabled_abilities(&self) -> Vec<Ability> {
        Ability::ALL
            .into_iter()
            .filter(|&a| self.abilities.get(a))
            .collect()
    }
}
