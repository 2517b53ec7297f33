//! What a worker receives for one stage: the resolved settings and specs the server stored
//! when the chain was submitted (`config` of a lease grant). Kept here, next to [`ChainSpec`],
//! so the server that writes it and the worker that reads it share one definition of its shape.
//!
//! [`ChainSpec`]: crate::spec::ChainSpec

use serde::{Deserialize, Serialize};

use crate::agent::{AgentConfig, AgentSpec, ConfigError};
use crate::kd::KdConfig;
use crate::spec::{ChainSpec, DatasetSpec, StageKind, StagePlan, StageSettings};

/// One stage's configuration, exactly as the server stores it per stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    pub settings: StageSettings,
    /// The distillation knobs; absent for S1, which has no teacher to distil from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kd: Option<KdConfig>,
    pub teacher: AgentSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub student: Option<AgentSpec>,
    pub dataset: DatasetSpec,
}

impl StageConfig {
    /// The configuration of `stage` of a validated `spec`: its kind's settings, the chain's
    /// KD knobs (not for S1) and its models' specs.
    ///
    /// # Errors
    /// A model of the stage is not in `spec.models` (the spec was not validated).
    pub fn for_stage(spec: &ChainSpec, stage: &StagePlan) -> Result<Self, String> {
        let model = |name: &str| {
            spec.models
                .get(name)
                .cloned()
                .ok_or_else(|| format!("models.{name}: no such model in the spec"))
        };
        Ok(StageConfig {
            settings: spec.settings(stage.kind).clone(),
            kd: (stage.kind != StageKind::S1).then(|| spec.kd.clone()),
            teacher: model(&stage.teacher)?,
            student: stage.student.as_deref().map(model).transpose()?,
            dataset: spec.dataset.clone(),
        })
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
