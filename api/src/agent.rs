//! Agent configuration: every size and rate of the model, the paper's presets (Table 3) and tiny
//! CPU presets, validation that names the offending field, and an analytic parameter count.
//!
//! Two types, as candle-transformers separates a checkpoint's wire config from its runtime
//! config: [`AgentSpec`] is what a chain spec writes (a preset name and/or any field, all
//! optional), [`AgentConfig`] is the resolved value with every field filled in — the one stored
//! in checkpoint metadata and passed to `icod_distill::model::Agent::new`.

use serde::{Deserialize, Serialize};

/// Why a configuration is unusable. Always names the field, so a wrong chain spec points the
/// user at the line to fix.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    #[error("agent config field `{field}`: {reason}")]
    Invalid { field: &'static str, reason: String },
    #[error("agent config field `preset`: unknown preset {0:?} (known: {known})", known = PRESETS.join(", "))]
    UnknownPreset(String),
    #[error("agent config field `{0}` is required when no preset is given")]
    Missing(&'static str),
}

impl ConfigError {
    /// The field the error is about (`"preset"` for an unknown preset).
    pub fn field(&self) -> &'static str {
        match self {
            ConfigError::Invalid { field, .. } | ConfigError::Missing(field) => field,
            ConfigError::UnknownPreset(_) => "preset",
        }
    }
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        reason: reason.into(),
    }
}

/// Feed-forward non-linearity. Both have cheap backward passes on CPU; tanh-GELU is deliberately
/// absent (its backward is slow in candle 0.11 on CPU).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// Exact (erf) GELU, as BERT/RoBERTa, DUET and GOAT use.
    #[default]
    Gelu,
    Relu,
}

/// Every preset name [`AgentConfig::preset`] knows.
pub const PRESETS: [&str; 8] = [
    "paper-l", "paper-b", "paper-m", "paper-s", "tiny-l", "tiny-b", "tiny-m", "tiny-s",
];

/// The resolved agent configuration.
///
/// The text encoder is RoBERTa-shaped (Sec. 3.2, "Textual Interpretation Ability"), the
/// panorama and cross-modal encoders are DUET/GOAT's; see `icod_distill::model` for the architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// Instruction vocabulary (RoBERTa: 50265). Set from the dataset for tiny presets.
    pub vocab_size: usize,
    /// Width 𝓗 of every module (Table 3).
    pub hidden: usize,
    /// Attention heads of every module; the paper uses hidden / 64.
    pub heads: usize,
    /// Feed-forward width (4 × hidden in every preset).
    pub intermediate: usize,
    /// ℓ_L: text (language) encoder layers.
    pub text_layers: usize,
    /// ℓ_P: panorama encoder layers.
    pub pano_layers: usize,
    /// ℓ_X: layers of each cross-modal encoder (local and global each have this many).
    pub cross_layers: usize,
    /// Width of the precomputed view features (CLIP ViT-B/16: 768). Set from the dataset.
    pub feat_dim: usize,
    /// Width of the per-view angle features; 4 = (sin θ, cos θ, sin φ, cos φ) as in Sec. 3.1.
    pub angle_dim: usize,
    /// Longest instruction (size of the text position table).
    pub max_text_len: usize,
    /// Size of the global map's step-embedding table; later steps share the last row.
    pub max_steps: usize,
    /// Dropout on hidden states (embeddings, attention and FFN outputs).
    pub dropout: f32,
    /// Dropout on attention probabilities.
    #[serde(default)]
    pub attn_dropout: f32,
    /// Dropout on the raw view features before the image embedding, in training only: GOAT's
    /// environment dropout (`--feat_dropout`, 0.5 in its R2R script). 0 in the tiny presets,
    /// whose synthetic features are few and already noisy.
    #[serde(default)]
    pub feat_dropout: f32,
    pub layer_norm_eps: f64,
    /// Standard deviation of the normal initialisation of weights (BERT's initializer_range).
    #[serde(default = "default_init_std")]
    pub init_std: f64,
    #[serde(default)]
    pub activation: Activation,
}

fn default_init_std() -> f64 {
    0.02
}

impl AgentConfig {
    /// A paper preset (`paper-l|b|m|s`, Table 3: 6 text / 2 panorama / 3 cross-modal layers,
    /// hidden 768/384/256/128, heads hidden/64, FFN 4×, RoBERTa vocabulary, CLIP features) or a
    /// tiny CPU preset (`tiny-l|b|m|s`: hidden 64/48/32/16, 2/1/1 layers, heads hidden/16).
    /// Tiny presets carry a default `vocab_size` and `feat_dim`; chain specs take both from the
    /// dataset, and code sets them with [`Self::with_vocab`] and [`Self::with_feat_dim`].
    pub fn preset(name: &str) -> Option<Self> {
        let paper = |hidden: usize| AgentConfig {
            vocab_size: 50265,
            hidden,
            heads: hidden / 64,
            intermediate: 4 * hidden,
            text_layers: 6,
            pano_layers: 2,
            cross_layers: 3,
            feat_dim: 768,
            angle_dim: 4,
            max_text_len: 512,
            max_steps: 100,
            dropout: 0.1,
            attn_dropout: 0.1,
            feat_dropout: 0.5,
            layer_norm_eps: 1e-12,
            init_std: 0.02,
            activation: Activation::Gelu,
        };
        let tiny = |hidden: usize| AgentConfig {
            vocab_size: 1024,
            hidden,
            heads: hidden / 16,
            intermediate: 4 * hidden,
            text_layers: 2,
            pano_layers: 1,
            cross_layers: 1,
            feat_dim: 64,
            angle_dim: 4,
            max_text_len: 128,
            max_steps: 32,
            dropout: 0.1,
            attn_dropout: 0.0,
            feat_dropout: 0.0,
            layer_norm_eps: 1e-12,
            init_std: 0.02,
            activation: Activation::Gelu,
        };
        Some(match name {
            "paper-l" => paper(768),
            "paper-b" => paper(384),
            "paper-m" => paper(256),
            "paper-s" => paper(128),
            "tiny-l" => tiny(64),
            "tiny-b" => tiny(48),
            "tiny-m" => tiny(32),
            "tiny-s" => tiny(16),
            _ => return None,
        })
    }

    pub fn with_vocab(mut self, vocab_size: usize) -> Self {
        self.vocab_size = vocab_size;
        self
    }

    pub fn with_feat_dim(mut self, feat_dim: usize) -> Self {
        self.feat_dim = feat_dim;
        self
    }

    pub fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("vocab_size", self.vocab_size),
            ("hidden", self.hidden),
            ("heads", self.heads),
            ("intermediate", self.intermediate),
            ("text_layers", self.text_layers),
            ("pano_layers", self.pano_layers),
            ("cross_layers", self.cross_layers),
            ("feat_dim", self.feat_dim),
            ("angle_dim", self.angle_dim),
            ("max_text_len", self.max_text_len),
            ("max_steps", self.max_steps),
        ];
        for (field, v) in positive {
            if v == 0 {
                return Err(invalid(field, "must be at least 1"));
            }
        }
        if self.head_dim() * self.heads != self.hidden {
            return Err(invalid(
                "heads",
                format!(
                    "hidden ({}) is not divisible by heads ({})",
                    self.hidden, self.heads
                ),
            ));
        }
        if self.vocab_size > u32::MAX as usize {
            return Err(invalid("vocab_size", "token ids are u32"));
        }
        for (field, p) in [
            ("dropout", self.dropout),
            ("attn_dropout", self.attn_dropout),
            ("feat_dropout", self.feat_dropout),
        ] {
            if !(0.0..1.0).contains(&p) {
                return Err(invalid(field, format!("{p} is not in [0, 1)")));
            }
        }
        if !(self.layer_norm_eps.is_finite() && self.layer_norm_eps > 0.0) {
            return Err(invalid("layer_norm_eps", "must be a positive number"));
        }
        if !(self.init_std.is_finite() && self.init_std > 0.0) {
            return Err(invalid("init_std", "must be a positive number"));
        }
        Ok(())
    }

    /// Trainable parameters per module, counted from the architecture (equal, variable by
    /// variable, to what `icod_distill::model::Agent::new` creates; a test checks it).
    pub fn param_breakdown(&self) -> ModuleCounts {
        let (h, i, a) = (
            self.hidden as u64,
            self.intermediate as u64,
            self.angle_dim as u64,
        );
        let ln = 2 * h;
        let lin = |inp: u64, out: u64| inp * out + out;
        // Attention block: query+bias, key without bias (softmax-invariant), value+bias,
        // output dense+bias, LayerNorm.
        let attn = lin(h, h) + h * h + lin(h, h) + lin(h, h) + ln;
        let ffn = lin(h, i) + lin(i, h) + ln;
        let self_layer = attn + ffn;
        let cross_layer = 2 * attn + ffn;
        // Prediction head H(·) of Sec. 3.2: dense, ReLU, LayerNorm, dense → 1.
        let head = lin(h, h) + ln;
        let text = (self.vocab_size as u64) * h
            + (self.max_text_len as u64) * h
            + ln
            + self.text_layers as u64 * self_layer;
        let visual = lin(self.feat_dim as u64, h)
            + ln
            + lin(a, h)
            + ln
            + ln
            + h // GAA pooling score (no bias: softmax-invariant)
            + self.pano_layers as u64 * self_layer;
        let local = lin(h, h)          // φ_l
            + lin(a, h)                // φ_lp
            + 4 * h                    // token types
            + ln
            + self.cross_layers as u64 * cross_layer
            + head
            + lin(h, 1); // local head output keeps its bias: far nodes get no local logit
        let global = lin(h, h)                    // φ_g
            + (self.max_steps as u64) * h         // step embeddings
            + 4 * h                               // token types
            + ln
            + self.heads as u64                   // distance bias, one slope per head
            + self.cross_layers as u64 * cross_layer
            + head
            + h; // global head output: no bias (it shifts every candidate equally)
        let decision = lin(2 * h, 2 * h) + 2 * ln + lin(2 * h, 1);
        ModuleCounts {
            text,
            visual,
            local,
            global,
            decision,
        }
    }

    /// Total trainable parameters.
    pub fn param_count(&self) -> u64 {
        self.param_breakdown().total()
    }
}

/// Views per panorama in R2R (12 headings × 3 elevations): the visual encoder's sequence length
/// and the FLOPs estimate's view count ([`crate::flops`]).
pub const PANO_VIEWS: usize = 36;

/// A count (parameters or FLOPs) per meta-ability module.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ModuleCounts {
    pub text: u64,
    pub visual: u64,
    pub local: u64,
    pub global: u64,
    pub decision: u64,
}

impl ModuleCounts {
    pub fn total(&self) -> u64 {
        self.text + self.visual + self.local + self.global + self.decision
    }
}

/// The wire form of an agent configuration: a preset and/or explicit fields (all optional), as a
/// chain spec writes it. Explicit fields override the preset's.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentSpec {
    pub preset: Option<String>,
    pub vocab_size: Option<usize>,
    pub hidden: Option<usize>,
    pub heads: Option<usize>,
    pub intermediate: Option<usize>,
    pub text_layers: Option<usize>,
    pub pano_layers: Option<usize>,
    pub cross_layers: Option<usize>,
    pub feat_dim: Option<usize>,
    pub angle_dim: Option<usize>,
    pub max_text_len: Option<usize>,
    pub max_steps: Option<usize>,
    pub dropout: Option<f32>,
    pub attn_dropout: Option<f32>,
    pub feat_dropout: Option<f32>,
    pub layer_norm_eps: Option<f64>,
    pub init_std: Option<f64>,
    pub activation: Option<Activation>,
    /// The weights the model starts from instead of a random initialisation (issue 18): in
    /// `icod run`, the path of an icod model checkpoint (safetensors, any stage's best or last);
    /// on a server, the id of a checkpoint it stores or of weights uploaded to it (`icod submit`
    /// uploads a local path and puts the id here). Applies where the model is new in the chain:
    /// S1 for the first model, S2/S4 for a student. Not part of the architecture.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<String>,
    /// With `init`: refuse weights that leave any variable of the model unset, naming it
    /// (`true`, the default), or initialise those from the seed and list them (`false`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_strict: Option<bool>,
    /// With `init`: the file's name prefixes → icod's (or DUET's) prefixes, tried before the
    /// built-in DUET/GOAT map, for a checkpoint whose modules are named otherwise, e.g.
    /// `{ "bert." = "lang_encoder." }`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_names: Option<std::collections::BTreeMap<String, String>>,
}

impl AgentSpec {
    /// `init_strict`, default `true`: a file that leaves a variable unset is refused.
    pub fn init_is_strict(&self) -> bool {
        self.init_strict.unwrap_or(true)
    }

    /// `init_names` as (file prefix, new prefix) pairs, longest file prefix first.
    pub fn init_renames(&self) -> Vec<(String, String)> {
        let mut pairs: Vec<(String, String)> = self
            .init_names
            .iter()
            .flatten()
            .map(|(a, b)| (a.clone(), b.clone()))
            .collect();
        pairs.sort_by(|a, b| b.0.len().cmp(&a.0.len()).then_with(|| a.0.cmp(&b.0)));
        pairs
    }

    /// Resolves the preset, applies the explicit fields and validates. Without a preset every
    /// size field must be given (rates default to the paper's: dropout 0.1, eps 1e-12, std 0.02).
    /// N.B. `heads` is never derived: overriding `hidden` keeps the preset's heads, and
    /// validation reports `heads` if they no longer divide it. `intermediate` follows the
    /// paper's 4 × hidden when `hidden` is overridden and it is not.
    pub fn into_config(self) -> Result<AgentConfig, ConfigError> {
        let base = match &self.preset {
            Some(name) => Some(
                AgentConfig::preset(name)
                    .ok_or_else(|| ConfigError::UnknownPreset(name.clone()))?,
            ),
            None => None,
        };
        macro_rules! pick {
            ($field:ident) => {
                match (self.$field, &base) {
                    (Some(v), _) => v,
                    (None, Some(b)) => b.$field,
                    (None, None) => return Err(ConfigError::Missing(stringify!($field))),
                }
            };
            ($field:ident, $default:expr) => {
                match (self.$field, &base) {
                    (Some(v), _) => v,
                    (None, Some(b)) => b.$field,
                    (None, None) => $default,
                }
            };
        }
        let hidden = pick!(hidden);
        let cfg = AgentConfig {
            vocab_size: pick!(vocab_size),
            hidden,
            heads: pick!(heads),
            // The paper's rule (FFN 4×) when the width is overridden without an explicit FFN.
            intermediate: match (self.intermediate, self.hidden, &base) {
                (Some(v), _, _) => v,
                (None, None, Some(b)) => b.intermediate,
                _ => 4 * hidden,
            },
            text_layers: pick!(text_layers),
            pano_layers: pick!(pano_layers),
            cross_layers: pick!(cross_layers),
            feat_dim: pick!(feat_dim),
            angle_dim: pick!(angle_dim, 4),
            max_text_len: pick!(max_text_len, 512),
            max_steps: pick!(max_steps, 100),
            dropout: pick!(dropout, 0.1),
            attn_dropout: pick!(attn_dropout, 0.1),
            feat_dropout: pick!(feat_dropout, 0.5),
            layer_norm_eps: pick!(layer_norm_eps, 1e-12),
            init_std: pick!(init_std, default_init_std()),
            activation: pick!(activation, Activation::Gelu),
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

/// A model's config for a dataset: what the spec says, with the vocabulary size and feature
/// width taken from the dataset when the spec leaves them open. One rule for `icod run` and
/// the workers, so the same spec builds the same model wherever it runs.
///
/// # Errors
/// The spec does not resolve to a valid config (unknown preset, missing or bad fields).
pub fn resolve_model_config(
    spec: &AgentSpec,
    dataset_vocab: Option<usize>,
    dataset_feat_dim: Option<usize>,
) -> Result<AgentConfig, ConfigError> {
    let mut cfg = spec.clone().into_config()?;
    if spec.vocab_size.is_none() {
        if let Some(v) = dataset_vocab {
            cfg.vocab_size = v;
        }
    }
    if spec.feat_dim.is_none() {
        if let Some(d) = dataset_feat_dim {
            cfg.feat_dim = d;
        }
    }
    cfg.validate()?;
    Ok(cfg)
}

#[cfg(test)]
mod tests;
