//! One stage runner (issue 16): the worker, `icod run` and `icod bench train` hand a stage's
//! models to [`run_stage`] and get back what it did to each, whatever the stage kind.

use std::path::Path;

use anyhow::Context;

use super::init_weights::{init_points, new_model, WeightsFile};
use super::reporter::Reporter;
use super::s1::Imitation;
use super::stage_dir::StageDir;
use super::trainer::{train, validation_points, Learner, LearnerInit, StageRun};
use super::validation::validate_splits;
use crate::env::Dataset;
use crate::kd::KdConfig;
use crate::model::AgentConfig;
use icod_api::spec::{StageKind, StageSettings};

pub use super::distill::{DistillInputs, Mode, StudentInit};
pub use super::trainer::ModelOutcome;

/// The models a stage starts from.
#[derive(Debug, Clone)]
pub enum StageInputs {
    /// S1: a new model of this config, from the seed or from `init`'s weights.
    S1 {
        name: String,
        config: AgentConfig,
        init: Option<WeightsFile>,
    },
    /// S2, S3, S4: a teacher and a student, and how the student learns from it.
    Distill(DistillInputs, KdConfig),
}

impl StageInputs {
    /// A stage of `kind` over `teacher` and `student`, built from where each model comes from:
    /// `config` (and `init`, the weights it starts from, if any) for a model the stage creates
    /// (S1's, S2/S4's student), `checkpoint` for one an earlier stage produced. The errors
    /// name what is missing.
    pub fn for_kind(
        kind: StageKind,
        teacher: &str,
        student: Option<&str>,
        kd: Option<&KdConfig>,
        config: impl Fn(&str) -> anyhow::Result<AgentConfig>,
        init: impl Fn(&str) -> anyhow::Result<Option<WeightsFile>>,
        checkpoint: impl Fn(&str) -> anyhow::Result<std::path::PathBuf>,
    ) -> anyhow::Result<Self> {
        if kind == StageKind::S1 {
            return Ok(StageInputs::S1 {
                name: teacher.to_string(),
                config: config(teacher)?,
                init: init(teacher)?,
            });
        }
        let student = student.context("a distillation stage has a student")?;
        let kd = kd.context("a distillation stage has [kd] settings")?;
        let (mode, init) = if kind == StageKind::S3 {
            (Mode::CoTrain, StudentInit::Checkpoint(checkpoint(student)?))
        } else {
            let config = config(student)?;
            match init(student)? {
                Some(weights) => (Mode::Distill, StudentInit::Initialised(config, weights)),
                None => (Mode::Distill, StudentInit::Scratch(config)),
            }
        };
        let inputs = DistillInputs {
            mode,
            teacher_name: teacher.to_string(),
            teacher: checkpoint(teacher)?,
            student_name: student.to_string(),
            student: init,
        };
        Ok(StageInputs::Distill(inputs, kd.clone()))
    }

    /// The models that learn in this stage, in the order their outcomes come.
    pub fn learning(&self) -> Vec<&str> {
        match self {
            StageInputs::S1 { name, .. } => StageKind::S1.learners(name, None),
            StageInputs::Distill(d, _) => {
                let kind = match d.mode {
                    Mode::CoTrain => StageKind::S3,
                    Mode::Distill => StageKind::S2,
                };
                kind.learners(&d.teacher_name, Some(&d.student_name))
            }
        }
    }

    /// Whether `dir` holds a resume checkpoint of every model that learns in this stage.
    pub fn can_resume(&self, dir: &Path) -> bool {
        let dir = StageDir::new(dir);
        self.learning()
            .iter()
            .all(|name| dir.existing_resume(name).is_some())
    }
}

/// What a stage did: each of its models (S2–S4: the teacher first, then the student).
#[derive(Debug, Clone)]
pub struct StageOutcome {
    pub models: Vec<ModelOutcome>,
}

impl StageOutcome {
    pub fn model(&self, name: &str) -> Option<&ModelOutcome> {
        self.models.iter().find(|m| m.name == name)
    }

    /// The best step of the model the stage trained last (its student; S1's one model).
    pub fn best_step(&self) -> Option<usize> {
        self.models
            .iter()
            .rfind(|m| m.trained)
            .and_then(|m| m.best_step)
    }
}

/// Runs one stage in `dir`, writing its checkpoints there. With `resume`, continues the run
/// whose resume checkpoints are in `dir` (see [`StageInputs::can_resume`]): the same
/// iterations, batches and random draws as an uninterrupted run.
pub fn run_stage(
    inputs: &StageInputs,
    settings: &StageSettings,
    dataset: &Dataset,
    dir: &Path,
    resume: bool,
    reporter: &mut dyn Reporter,
) -> anyhow::Result<StageOutcome> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let stage_dir = StageDir::new(dir);
    anyhow::ensure!(
        !resume || inputs.can_resume(dir),
        "{}: no resume checkpoint for every learning model",
        dir.display()
    );
    let run = StageRun {
        settings,
        dataset,
        dir: &stage_dir,
        resume,
    };
    let models = match inputs {
        StageInputs::S1 { name, config, init } => {
            let (agent, varmap, report) = new_model(config, settings.seed, init.as_ref(), dataset)?;
            // A model given trained weights enters validated, as S2–S4's models do: the
            // report shows what it starts from, and the stage never hands on a worse one.
            let defer = reporter.validates_elsewhere();
            let before = match &report {
                Some(report) if defer => {
                    if !resume {
                        reporter.metrics(&init_points(None, report))?;
                    }
                    None
                }
                Some(report) => {
                    let before = validate_splits(
                        &agent,
                        dataset,
                        settings.eval_batch_size,
                        settings.eval_episodes,
                    )?;
                    if !resume {
                        let mut points = init_points(None, report);
                        points.extend(validation_points(None, &before, 0));
                        reporter.metrics(&points)?;
                    }
                    Some(before)
                }
                None => None,
            };
            let learner = Learner::new(
                LearnerInit {
                    index: 0,
                    name: name.clone(),
                    metric_model: None,
                    cfg: config.clone(),
                    agent,
                    varmap,
                    aux: None,
                    from_scratch: true,
                    enters_trained: report.is_some(),
                    before,
                },
                settings,
                &stage_dir,
            )?;
            let mut step = Imitation { settings, dataset };
            train(vec![learner], &mut step, run, reporter)?
        }
        StageInputs::Distill(d, kd) => super::distill::run(d, kd, run, reporter)?,
    };
    Ok(StageOutcome { models })
}
