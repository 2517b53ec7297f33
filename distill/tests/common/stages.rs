//! The stage runner called as the training tests call it: S1 for one model, a distillation
//! stage for its inputs. Included with `#[path = "common/stages.rs"] mod stages;`.
#![allow(dead_code)]

use std::path::Path;

use icod_api::spec::StageSettings;
use icod_distill::env::Dataset;
use icod_distill::kd::KdConfig;
use icod_distill::model::AgentConfig;
use icod_distill::train::stage::DistillInputs;
use icod_distill::train::{run_stage, ModelOutcome, Reporter, StageInputs, StageOutcome};

/// Settings of a few iterations that validate every second one on 8 episodes, with one
/// teacher-forcing-only iteration first: what the stage tests train with.
pub fn small_settings(iterations: usize) -> StageSettings {
    StageSettings {
        iterations,
        batch_size: 4,
        eval_every: 2,
        eval_episodes: 8,
        teacher_forcing_only: 1,
        seed: 5,
        ..StageSettings::default()
    }
}

/// S1 of the model `name` in `dir`, resumed from its resume checkpoint there when `resume`.
pub fn s1(
    name: &str,
    config: &AgentConfig,
    settings: &StageSettings,
    dataset: &Dataset,
    dir: &Path,
    resume: bool,
    reporter: &mut dyn Reporter,
) -> anyhow::Result<ModelOutcome> {
    let inputs = StageInputs::S1 {
        init: None,
        name: name.to_string(),
        config: config.clone(),
    };
    let mut out = run_stage(&inputs, settings, dataset, dir, resume, reporter)?;
    Ok(out.models.remove(0))
}

/// The distillation stage (S2, S3 or S4) of `inputs` in `dir`.
pub fn distill(
    inputs: &DistillInputs,
    settings: &StageSettings,
    kd: &KdConfig,
    dataset: &Dataset,
    dir: &Path,
    resume: bool,
    reporter: &mut dyn Reporter,
) -> anyhow::Result<StageOutcome> {
    let inputs = StageInputs::Distill(inputs.clone(), kd.clone());
    run_stage(&inputs, settings, dataset, dir, resume, reporter)
}
