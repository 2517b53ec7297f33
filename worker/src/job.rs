//! One leased stage on this worker: its inputs fetched, its runner (S1, or S2/S3/S4) run on a
//! blocking thread, and the checkpoints it hands on.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use icod_api::spec::StageKind;
use icod_api::stage::{resolve_model_config, StageConfig};
use icod_distill::train::data::open_dataset;
use icod_distill::train::distill::{can_resume, run_distill, DistillInputs, Mode, StudentInit};
use icod_distill::train::memory::reset_peak_rss;
use icod_distill::train::s1::run_s1;
use icod_distill::train::{CheckpointKind, StageDir};
use tokio_util::sync::CancellationToken;

use crate::client::{Client, ClientError};
use crate::costs::{report_model_costs, report_peak_rss};
use crate::heartbeat::Flags;
use crate::reporter::WorkerReporter;
use crate::transfer::{fetch_blob, Output};
use crate::wire::Grant;

/// Why a stage did not produce its outputs; decides what the server is told.
#[derive(Debug, thiserror::Error)]
pub(crate) enum StageError {
    /// The stage cannot run as configured: failing again would not help.
    #[error("{0}")]
    Config(String),
    /// A fault while running (I/O, numerics, a download): worth another attempt.
    #[error("{0:#}")]
    Runtime(anyhow::Error),
}

/// Everything the blocking runner needs, owned.
pub(crate) struct Job {
    kind: StageKind,
    config: StageConfig,
    teacher: String,
    student: Option<String>,
    /// Input checkpoints by model.
    inputs: HashMap<String, PathBuf>,
    dir: PathBuf,
    cache: PathBuf,
    data_root: PathBuf,
    /// Resume checkpoints were placed in `dir` under the runner's names.
    resumed: bool,
}

/// Fetches the grant's inputs and resume checkpoints into `dir`, then runs its stage on a
/// blocking thread; returns the outputs still to upload.
#[allow(clippy::too_many_arguments)]
pub(crate) async fn prepare_and_run(
    client: &Client,
    cache: &Path,
    data_root: &Path,
    grant: &Grant,
    dir: &Path,
    flags: &Arc<Flags>,
    lease_period: Duration,
    shutdown: &CancellationToken,
) -> Result<Vec<Output>, StageError> {
    let config: StageConfig = serde_json::from_value(grant.config.clone())
        .map_err(|e| StageError::Config(format!("the stage's config does not parse: {e}")))?;
    let kind = grant.kind;
    let runtime = |e: ClientError| StageError::Runtime(anyhow::Error::new(e));
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir)
        .map_err(|e| StageError::Runtime(anyhow::anyhow!("creating {}: {e}", dir.display())))?;
    let mut inputs = HashMap::new();
    for c in &grant.inputs {
        let path = fetch_blob(client, cache, c, Instant::now() + lease_period)
            .await
            .map_err(runtime)?;
        inputs.insert(c.model.clone(), path);
    }
    // The server names what this attempt continues from: per learning model its resume
    // checkpoint and the best checkpoint as of that iteration, which the runner hands on if
    // nothing better comes (an earlier attempt's stage directory is gone).
    for c in &grant.resume {
        let blob = fetch_blob(client, cache, c, Instant::now() + lease_period)
            .await
            .map_err(runtime)?;
        let to = dir.join(c.kind.file_name(&c.model));
        std::fs::copy(&blob, &to).map_err(|e| {
            StageError::Runtime(anyhow::anyhow!("copying to {}: {e}", to.display()))
        })?;
        tracing::info!(model = %c.model, kind = %c.kind, checkpoint = %c.id, iteration = ?c.iteration,
                       "resuming from a checkpoint of attempt {}", c.attempt);
    }
    let resumed = grant
        .resume
        .iter()
        .any(|c| c.kind == CheckpointKind::Resume);
    let job = Job {
        kind,
        config,
        teacher: grant.teacher.clone(),
        student: grant.student.clone(),
        inputs,
        dir: dir.to_path_buf(),
        cache: cache.to_path_buf(),
        data_root: data_root.to_path_buf(),
        resumed,
    };
    if shutdown.is_cancelled() {
        return Err(StageError::Runtime(anyhow::anyhow!(
            "shut down before the stage started"
        )));
    }
    let mut reporter = WorkerReporter::new(
        client.clone(),
        grant.lease_id.clone(),
        flags.clone(),
        shutdown.clone(),
        lease_period,
    );
    let (outputs, mut reporter) = tokio::task::spawn_blocking(move || {
        reset_peak_rss();
        let r = run_job(&job, &mut reporter);
        if let Ok(outputs) = &r {
            report_model_costs(outputs, job.config.settings.iterations, &mut reporter);
            report_peak_rss(job.config.settings.iterations, &mut reporter);
        }
        reporter.flush();
        (r, reporter)
    })
    .await
    .map_err(|e| StageError::Runtime(anyhow::anyhow!("the stage runner panicked: {e}")))?;
    // N.B. flushed again outside the runner thread in case its last flush failed; and the
    // outputs this lease uploaded already (a best checkpoint, when it improved) are not sent
    // twice.
    tokio::task::spawn_blocking(move || {
        reporter.flush();
        let outputs = outputs?;
        Ok(outputs
            .into_iter()
            .filter(|o| !reporter.uploaded_already(o))
            .collect())
    })
    .await
    .map_err(|e| StageError::Runtime(anyhow::anyhow!("{e}")))?
}

/// Runs the stage's runner; blocking.
fn run_job(job: &Job, reporter: &mut WorkerReporter) -> Result<Vec<Output>, StageError> {
    let settings = &job.config.settings;
    let dataset = open_dataset(&job.config.dataset, &job.cache.join("data"), &job.data_root)
        .map_err(|e| StageError::Config(format!("the stage's dataset: {e:#}")))?;
    let vocab = Some(dataset.vocab_size());
    let feat_dim = dataset.features().map(|f| f.dim());
    if feat_dim.is_none() {
        return Err(StageError::Config(
            "the dataset has no features: training needs them".into(),
        ));
    }
    let input = |model: &str| {
        job.inputs.get(model).cloned().ok_or_else(|| {
            StageError::Config(format!("the server sent no checkpoint of model {model}"))
        })
    };
    let model_config = |spec, name: &str| {
        resolve_model_config(spec, vocab, feat_dim)
            .map_err(|e| StageError::Config(format!("model {name}: {e}")))
    };
    match job.kind {
        StageKind::S1 => {
            let cfg = model_config(&job.config.teacher, &job.teacher)?;
            let resume = StageDir::new(&job.dir)
                .existing_resume(&job.teacher)
                .filter(|_| job.resumed);
            let out = run_s1(
                &job.teacher,
                &cfg,
                settings,
                &dataset,
                &job.dir,
                resume.as_deref(),
                reporter,
            )
            .map_err(StageError::Runtime)?;
            let iterations = settings.iterations;
            let mut outputs = vec![Output {
                model: job.teacher.clone(),
                kind: CheckpointKind::Best,
                iteration: out.best_step.unwrap_or(iterations),
                file: out.best.unwrap_or_else(|| out.last.clone()),
            }];
            outputs.push(Output {
                model: job.teacher.clone(),
                kind: CheckpointKind::Last,
                iteration: iterations,
                file: out.last,
            });
            Ok(outputs)
        }
        StageKind::S2 | StageKind::S3 | StageKind::S4 => {
            let student = job
                .student
                .clone()
                .ok_or_else(|| StageError::Config("a distillation stage has a student".into()))?;
            let kd = job.config.kd.as_ref().ok_or_else(|| {
                StageError::Config("a distillation stage has [kd] settings".into())
            })?;
            let (mode, init) = if job.kind == StageKind::S3 {
                (Mode::CoTrain, StudentInit::Checkpoint(input(&student)?))
            } else {
                let spec = job.config.student.as_ref().ok_or_else(|| {
                    StageError::Config(format!("no model spec for the student {student}"))
                })?;
                (
                    Mode::Distill,
                    StudentInit::Scratch(model_config(spec, &student)?),
                )
            };
            let inputs = DistillInputs {
                mode,
                teacher_name: job.teacher.clone(),
                teacher: input(&job.teacher)?,
                student_name: student,
                student: init,
            };
            let resume = job.resumed && can_resume(&inputs, &job.dir);
            let out = run_distill(&inputs, settings, kd, &dataset, &job.dir, resume, reporter)
                .map_err(StageError::Runtime)?;
            let mut outputs = Vec::new();
            for m in out.models {
                // N.B. the frozen teacher too: the server hands a stage only its direct
                // dependencies' outputs, and the S3 after an S2 needs the S2's teacher.
                outputs.push(Output {
                    model: m.name.clone(),
                    kind: CheckpointKind::Best,
                    iteration: m.best_step,
                    file: m.output,
                });
                if let Some(last) = m.last {
                    outputs.push(Output {
                        model: m.name,
                        kind: CheckpointKind::Last,
                        iteration: settings.iterations,
                        file: last,
                    });
                }
            }
            Ok(outputs)
        }
    }
}
