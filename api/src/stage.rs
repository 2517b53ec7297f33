//! What a worker receives for one stage: the resolved settings and specs the server stored
//! when the chain was submitted (`config` of a lease grant). Kept here, next to [`ChainSpec`],
//! so the server that writes it and the worker that reads it share one definition of its shape.
//!
//! [`ChainSpec`]: crate::spec::ChainSpec

use serde::{Deserialize, Serialize};

use crate::agent::AgentSpec;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-model chain with its own S2 iterations.
    fn spec() -> ChainSpec {
        serde_json::from_value(serde_json::json!({
            "name": "t",
            "chain": ["L", "B"],
            "dataset": {"synthetic": {"seed": 1}},
            "models": {"L": {"preset": "tiny-l"}, "B": {"preset": "tiny-b"}},
            "s2": {"iterations": 7},
        }))
        .unwrap()
    }

    #[test]
    fn a_stage_s_config_carries_its_kind_s_settings_and_models_and_round_trips() {
        let spec = spec();
        let plan = spec.stages();
        let s1 = StageConfig::for_stage(&spec, &plan[0]).unwrap();
        assert!(
            s1.kd.is_none() && s1.student.is_none(),
            "S1 distils nothing"
        );
        assert_eq!(s1.teacher, spec.models["L"]);
        let s2 = StageConfig::for_stage(&spec, &plan[1]).unwrap();
        assert_eq!(s2.settings.iterations, 7);
        assert_eq!(s2.kd.as_ref(), Some(&spec.kd));
        assert_eq!(s2.student.as_ref(), Some(&spec.models["B"]));
        // What the server stores is what the worker parses, field for field.
        let json = serde_json::to_string(&s2).unwrap();
        assert_eq!(serde_json::from_str::<StageConfig>(&json).unwrap(), s2);
        let mut extra: serde_json::Value = serde_json::from_str(&json).unwrap();
        extra["unknown"] = serde_json::json!(1);
        assert!(serde_json::from_value::<StageConfig>(extra).is_err());
    }

    #[test]
    fn a_stage_naming_a_model_the_spec_lacks_is_an_error_naming_it() {
        let spec = spec();
        let mut stage = spec.stages()[1].clone();
        stage.student = Some("X".into());
        assert_eq!(
            StageConfig::for_stage(&spec, &stage).unwrap_err(),
            "models.X: no such model in the spec"
        );
    }
}
