//! One leased stage on this worker: its inputs fetched, the stage runner (`train::run_stage`) run
//! on a blocking thread, and the checkpoints it hands on.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use icod_api::agent::resolve_model_config;
use icod_api::spec::StageKind;
use icod_api::stage::StageConfig;
use icod_distill::env::Dataset;
use icod_distill::train::init_weights::WeightsFile;
use icod_distill::train::memory::reset_peak_rss;
use icod_distill::train::{run_stage, CheckpointKind, StageInputs};
use tokio_util::sync::CancellationToken;

use crate::client::{Client, ClientError};
use crate::costs::{report_model_costs, report_peak_rss};
use crate::datasets::{open_shared, DatasetCache};
use crate::heartbeat::{periods, Flags};
use crate::reporter::WorkerReporter;
use crate::transfer::{fetch_blob, fetch_init, Output};
use crate::worker::WorkerOptions;
use icod_api::lease::Grant;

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
    /// The weights files new models start from, by model.
    init: HashMap<String, PathBuf>,
    dir: PathBuf,
    cache: PathBuf,
    data_root: PathBuf,
    /// Resume checkpoints were placed in `dir` under the runner's names.
    resumed: bool,
}

/// Fetches the grant's inputs and resume checkpoints into `dir`, then runs its stage on a
/// blocking thread; returns the outputs still to upload.
pub(crate) async fn prepare_and_run(
    client: &Client,
    opts: &WorkerOptions,
    grant: &Grant,
    dir: &Path,
    flags: &Arc<Flags>,
    datasets: &mut DatasetCache,
    shutdown: &CancellationToken,
) -> Result<Vec<Output>, StageError> {
    let (_, lease_period) = periods(grant.heartbeat_ms);
    let (cache, data_root) = (opts.cache.as_path(), opts.data_root.as_path());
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
    let mut init = HashMap::new();
    for w in &grant.init {
        let path = fetch_init(client, cache, w, Instant::now() + lease_period)
            .await
            .map_err(runtime)?;
        tracing::info!(model = %w.model, weights = %w.id, "starting the model from given weights");
        init.insert(w.model.clone(), path);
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
    let dataset_spec = config.dataset.clone();
    let cached = datasets.get(&dataset_spec);
    let job = Job {
        kind,
        config,
        teacher: grant.teacher.clone(),
        student: grant.student.clone(),
        inputs,
        init,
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
    // N.B. a worker that runs one stage and exits (`once`) validates in place: nobody may
    // be left to score its candidates.
    let mut reporter = WorkerReporter::new(
        client.clone(),
        grant.lease_id.clone(),
        flags.clone(),
        shutdown.clone(),
        lease_period,
    )
    .validating_elsewhere(!opts.once);
    let (outputs, mut reporter, dataset) = tokio::task::spawn_blocking(move || {
        reset_peak_rss();
        let dataset = open_shared(
            cached,
            &job.config.dataset,
            &job.cache.join("data"),
            &job.data_root,
        );
        let r = match &dataset {
            Ok(dataset) => run_job(&job, dataset, &mut reporter),
            Err(e) => Err(StageError::Config(format!("the stage's dataset: {e:#}"))),
        };
        if let Ok(outputs) = &r {
            report_model_costs(outputs, job.config.settings.iterations, &mut reporter);
            report_peak_rss(job.config.settings.iterations, &mut reporter);
        }
        reporter.flush();
        (r, reporter, dataset.ok())
    })
    .await
    .map_err(|e| StageError::Runtime(anyhow::anyhow!("the stage runner panicked: {e}")))?;
    if let Some(dataset) = dataset {
        datasets.keep(&dataset_spec, dataset);
    }
    // N.B. flushed again outside the runner thread in case its last flush failed; and the
    // outputs this lease uploaded already (a best checkpoint, when it improved) are not sent
    // twice.
    tokio::task::spawn_blocking(move || {
        reporter.flush();
        reporter.send_pending_candidates();
        let outputs = outputs?;
        Ok(outputs
            .into_iter()
            .filter(|o| !reporter.uploaded_already(o))
            .collect())
    })
    .await
    .map_err(|e| StageError::Runtime(anyhow::anyhow!("{e}")))?
}

/// Runs the stage's runner on `dataset`, the stage's; blocking.
fn run_job(
    job: &Job,
    dataset: &Dataset,
    reporter: &mut WorkerReporter,
) -> Result<Vec<Output>, StageError> {
    let settings = &job.config.settings;
    let vocab = Some(dataset.vocab_size());
    let feat_dim = dataset.features().map(|f| f.dim());
    if feat_dim.is_none() {
        return Err(StageError::Config(
            "the dataset has no features: training needs them".into(),
        ));
    }
    let checkpoint = |model: &str| {
        job.inputs
            .get(model)
            .cloned()
            .ok_or_else(|| anyhow::anyhow!("the server sent no checkpoint of model {model}"))
    };
    let spec_of = |model: &str| {
        let spec = if model == job.teacher {
            Some(&job.config.teacher)
        } else {
            job.config.student.as_ref()
        };
        spec.ok_or_else(|| anyhow::anyhow!("no model spec for the student {model}"))
    };
    let config = |model: &str| {
        resolve_model_config(spec_of(model)?, vocab, feat_dim)
            .map_err(|e| anyhow::anyhow!("model {model}: {e}"))
    };
    // N.B. a spec with `init` whose weights the server did not send is refused rather than
    // trained from the seed.
    let init = |model: &str| {
        let spec = spec_of(model)?;
        match (&spec.init, job.init.get(model)) {
            (None, _) => Ok(None),
            (Some(_), Some(path)) => Ok(Some(WeightsFile::for_spec(path.clone(), spec))),
            (Some(id), None) => Err(anyhow::anyhow!(
                "models.{model}.init is {id}, but the server sent no weights for it"
            )),
        }
    };
    let inputs = StageInputs::for_kind(
        job.kind,
        &job.teacher,
        job.student.as_deref(),
        job.config.kd.as_ref(),
        config,
        init,
        checkpoint,
    )
    .map_err(|e| StageError::Config(format!("{e:#}")))?;
    let resume = job.resumed && inputs.can_resume(&job.dir);
    let out = run_stage(&inputs, settings, dataset, &job.dir, resume, reporter)
        .map_err(StageError::Runtime)?;
    let mut outputs = Vec::new();
    for m in out.models {
        // N.B. a frozen teacher too: the server hands a stage only its direct dependencies'
        // outputs, and the S3 after an S2 needs the S2's teacher. A trained model kept no best
        // here: its candidates are scored elsewhere, and the server picks its best from them.
        if let Some(step) = m.best_step {
            outputs.push(Output {
                model: m.name.clone(),
                kind: CheckpointKind::Best,
                iteration: step,
                file: m.output,
            });
        }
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
