//! The VLN agent of the paper's Sec. 3.2: a DUET/GOAT-style dual-scale graph transformer
//! (without GOAT's causal modules) made of five meta-ability modules, each exposing its
//! meta-knowledge for MAKD (Sec. 4.1).
//!
//! Per episode: [`Agent::encode_text`] (text ability, F_I). Per step:
//! 1. [`Agent::encode_panorama`] — visual ability: 36 views + angles → F_v and the GAA-pooled
//!    panorama;
//! 2. the caller updates its topological map with this encoding (current node ← pooled,
//!    unvisited neighbours ← running mean of the views that see them) and builds a
//!    [`GraphInput`]; the map lives outside the model because rollouts own the graph;
//! 3. [`Agent::step`] — local cross-modal (views), global cross-modal (map nodes) and decision
//!    (fused logits). It returns the logits, the candidate mask, the next \[MEM\] and one
//!    [`MetaKnowledge`] with every module's last-layer states and attention.
//!
//! Logit convention: index 0 = stop, index k = node k − 1 of [`GraphInput::node_embeds`].
//! Invalid candidates (padding, visited nodes) hold [`MASKED_LOGIT`].
//!
//! Randomness: forward passes take `train` and a caller RNG (`&mut dyn RngCore`, e.g. a
//! `ChaCha8Rng`) for dropout; initialisation is [`init_varmap`] from a seed. candle's own CPU
//! RNG is never used, so runs are reproducible.
//!
//! Variable names follow BERT/DUET (`text.encoder.layer.0.attention.self.query.weight`, …), under
//! the five module prefixes `text.`, `visual.`, `local.`, `global.`, `decision.`.

mod agent;
mod attention_softmax;
mod dropout;
mod embedding;
pub mod fused;

mod init;
mod knowledge;
mod layers;
mod linear;
#[cfg(test)]
mod test_support;
mod text;
mod timing;
pub(crate) mod vector_math;
mod visual;

pub use agent::{Agent, GraphInput, GroundingScores, StepOutput};
pub use icod_api::agent::{
    Activation, AgentConfig, AgentSpec, ConfigError, ModuleCounts, PANO_VIEWS, PRESETS,
};
// The analytic FLOPs estimate lives in `icod_api`: the server needs it without candle.
pub use icod_api::flops::{
    decision_flops, episode_flops, flops_per_step, text_keys_flops, StepShape, PAPER_SETTING,
};
pub use init::{init_kind, init_varmap, param_count, param_count_under, InitKind};
pub use knowledge::{Ability, AbilityKnowledge, CrossAttention, DecisionKnowledge, MetaKnowledge};
pub use text::TextEncoding;
pub use timing::{measured_shape, sgemm_gflops_per_s, steps_per_second, time_steps, StepInputs};
pub use visual::{PanoEncoding, PanoInput};

/// The logit of an invalid candidate. Finite on purpose: `exp` underflows to exactly 0 in f32,
/// so its probability is exactly 0, yet `0 · log p` and teacher−student logit differences stay
/// finite in KL and cross-entropy (with −∞ they are NaN).
pub const MASKED_LOGIT: f32 = -1e9;

/// The parameter prefixes of the five modules, in [`Ability::ALL`] order.
pub const MODULE_PREFIXES: [&str; 5] = ["text.", "visual.", "local.", "global.", "decision."];

#[cfg(test)]
mod tests;
