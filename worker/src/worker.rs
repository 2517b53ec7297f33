//! The worker loop: register, long-poll for a lease, run its stage, report, repeat.
//!
//! One stage at a time. The runner (CPU-bound, blocking) runs on a blocking thread and talks
//! to the server through [`WorkerReporter`], which blocks on the async client: metrics are
//! batched (every second or 500 points), resume checkpoints are uploaded before the runner
//! goes on, so a worker killed at any moment loses at most the iterations since the last one.
//! A heartbeat task renews the lease; the runner stops at its next iteration when the server
//! says cancel, when the lease is gone (409), when no heartbeat got through for a whole lease
//! period, or on shutdown (SIGTERM/SIGINT, via the caller's token).
//!
//! On shutdown the runner writes and uploads a resume checkpoint; the lease is then left to
//! expire rather than failed, because a failure would use up one of the stage's attempts and a
//! stopped worker is not the stage's fault (the server requeues an expired lease for free).

use std::collections::HashMap;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, LazyLock, Mutex, PoisonError};
use std::time::{Duration, Instant};

use icod_api::agent::AgentConfig;
use icod_api::flops::{flops_per_step, PAPER_SETTING};
use icod_api::spec::StageKind;
use icod_api::stage::{resolve_model_config, StageConfig};
use icod_distill::model::steps_per_second;
use icod_distill::train::checkpoint::read_config;
use icod_distill::train::data::open_dataset;
use icod_distill::train::distill::{can_resume, run_distill, DistillInputs, Mode, StudentInit};
use icod_distill::train::memory::{peak_rss_mib, reset_peak_rss};
use icod_distill::train::s1::run_s1;
use icod_distill::train::{CheckpointKind, MetricPoint, Reporter, StageDir};
use tokio::runtime::Handle;
use tokio_util::sync::CancellationToken;

use crate::client::{sha256_file, Client, ClientError, ClientResult};
use crate::wire::{Checkpoint, Grant, Point};

/// How a worker finds its server and where it keeps its files.
#[derive(Debug, Clone)]
pub struct WorkerOptions {
    pub server: String,
    pub token: String,
    /// For people (the server's worker list): usually the host name.
    pub name: String,
    /// Downloaded checkpoints (by sha256), generated datasets and stage scratch directories.
    pub cache: PathBuf,
    /// Where R2R datasets named by relative paths live.
    pub data_root: PathBuf,
    /// Run one stage, then exit.
    pub once: bool,
    /// How long one long poll may wait for a stage.
    pub poll_wait: Duration,
}

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Why a stage did not produce its outputs; decides what the server is told.
#[derive(Debug, thiserror::Error)]
enum StageError {
    /// The stage cannot run as configured: failing again would not help.
    #[error("{0}")]
    Config(String),
    /// A fault while running (I/O, numerics, a download): worth another attempt.
    #[error("{0:#}")]
    Runtime(anyhow::Error),
}

/// Set by the heartbeat task and the reporter; read by the runner through `should_stop`.
#[derive(Debug, Default)]
struct Flags {
    canceled: AtomicBool,
    lost: AtomicBool,
}

impl Flags {
    fn canceled(&self) -> bool {
        self.canceled.load(Ordering::Relaxed)
    }
    fn lost(&self) -> bool {
        self.lost.load(Ordering::Relaxed)
    }
}

const MAX_BACKOFF: Duration = Duration::from_secs(10);

/// Calls `f` until it succeeds, fails for good, `deadline` passes, or (when `shutdown` is
/// given) the worker is shutting down. Only transient errors are retried, with doubling
/// backoff.
async fn retry<T, F, Fut>(
    what: &str,
    deadline: Option<Instant>,
    shutdown: Option<&CancellationToken>,
    mut f: F,
) -> ClientResult<T>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = ClientResult<T>>,
{
    let mut backoff = Duration::from_millis(250);
    loop {
        match f().await {
            Ok(v) => return Ok(v),
            Err(e) if e.is_transient() => {
                if deadline.is_some_and(|d| Instant::now() + backoff > d) {
                    return Err(e);
                }
                tracing::warn!(error = %e, retry_in = ?backoff, "{what} failed; retrying");
                match shutdown {
                    Some(s) => tokio::select! {
                        _ = tokio::time::sleep(backoff) => {}
                        _ = s.cancelled() => return Err(e),
                    },
                    None => tokio::time::sleep(backoff).await,
                }
                backoff = (backoff * 2).min(MAX_BACKOFF);
            }
            Err(e) => return Err(e),
        }
    }
}

/// Runs until `shutdown` is cancelled (or after one stage with `once`).
///
/// # Errors
/// Only what retrying cannot fix: a refused token, an unwritable cache.
pub async fn run_worker(
    opts: WorkerOptions,
    shutdown: CancellationToken,
) -> Result<(), WorkerError> {
    let anonymous = Client::new(&opts.server, &opts.token)?;
    for dir in ["blobs", "data", "stages"] {
        let d = opts.cache.join(dir);
        std::fs::create_dir_all(&d).map_err(|source| WorkerError::Io { path: d, source })?;
    }
    let register = || async {
        retry("registering", None, Some(&shutdown), || {
            anonymous.register(&opts.name)
        })
        .await
    };
    let mut worker = match register().await {
        Ok(w) => w,
        Err(_) if shutdown.is_cancelled() => return Ok(()),
        Err(e) => return Err(e.into()),
    };
    // From here on every request names this worker, so its leases answer to it alone.
    let mut client = anonymous.as_worker(&worker.key);
    tracing::info!(id = %worker.id, server = %client.base(), "worker registered");
    let mut backoff = Duration::from_millis(250);
    while !shutdown.is_cancelled() {
        let polled = tokio::select! {
            r = client.lease(&worker.id, opts.poll_wait) => r,
            _ = shutdown.cancelled() => break,
        };
        match polled {
            Ok(Some(grant)) => {
                backoff = Duration::from_millis(250);
                run_lease(&client, &opts, grant, &shutdown).await;
                if opts.once {
                    break;
                }
            }
            Ok(None) => backoff = Duration::from_millis(250),
            Err(e) if e.status() == Some(reqwest::StatusCode::NOT_FOUND) => {
                // The server forgot us (a new database): introduce ourselves again.
                tracing::warn!(error = %e, "the server does not know this worker; registering again");
                worker = match register().await {
                    Ok(w) => w,
                    Err(_) if shutdown.is_cancelled() => break,
                    Err(e) => return Err(e.into()),
                };
                client = anonymous.as_worker(&worker.key);
            }
            Err(e) if e.is_transient() => {
                tracing::warn!(error = %e, retry_in = ?backoff, "polling for a stage failed");
                tokio::select! {
                    _ = tokio::time::sleep(backoff) => {}
                    _ = shutdown.cancelled() => break,
                }
                backoff = (backoff * 2).min(MAX_BACKOFF);
            }
            Err(e) => return Err(e.into()),
        }
    }
    tracing::info!("worker stopped");
    Ok(())
}

fn parse_kind(kind: &str) -> Option<StageKind> {
    Some(match kind {
        "s1" => StageKind::S1,
        "s2" => StageKind::S2,
        "s3" => StageKind::S3,
        "s4" => StageKind::S4,
        _ => return None,
    })
}

/// Downloads a checkpoint into the blob cache unless it is there already; returns its path.
/// Gives up at `deadline`: by then the lease is gone anyway.
async fn fetch_blob(
    client: &Client,
    cache: &Path,
    c: &Checkpoint,
    deadline: Instant,
) -> ClientResult<PathBuf> {
    let path = cache
        .join("blobs")
        .join(format!("{}.safetensors", c.sha256));
    if path.is_file() {
        let p = path.clone();
        let sha = tokio::task::spawn_blocking(move || sha256_file(&p))
            .await
            .map_err(|e| ClientError::Io {
                path: path.clone(),
                source: std::io::Error::other(e),
            })?;
        if sha.as_deref().ok() == Some(c.sha256.as_str()) {
            return Ok(path);
        }
        tracing::warn!(file = %path.display(), "cached checkpoint does not match its hash; fetching again");
    }
    retry("downloading a checkpoint", Some(deadline), None, || {
        client.download_checkpoint(&c.id, &c.sha256, &path)
    })
    .await?;
    Ok(path)
}

/// Everything the blocking runner needs, owned.
struct Job {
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

/// A file to upload once the stage has finished.
struct Output {
    model: String,
    kind: CheckpointKind,
    /// The iteration it holds the weights of.
    iteration: usize,
    file: PathBuf,
}

async fn run_lease(
    client: &Client,
    opts: &WorkerOptions,
    grant: Grant,
    shutdown: &CancellationToken,
) {
    let lease = grant.lease_id.clone();
    tracing::info!(lease = %lease, stage = %grant.stage, attempt = grant.attempt, "stage leased");
    let flags = Arc::new(Flags::default());
    // N.B. from the heartbeat interval (a third of the lease), not `expires_at`: the server's
    // clock need not agree with ours.
    let lease_period = Duration::from_millis(
        u64::try_from(grant.heartbeat_ms.saturating_mul(3))
            .unwrap_or(0)
            .max(1000),
    );
    let done = CancellationToken::new();
    let beat = tokio::spawn(heartbeat(
        client.clone(),
        lease.clone(),
        Duration::from_millis(u64::try_from(grant.heartbeat_ms).unwrap_or(1000).max(100)),
        lease_period,
        flags.clone(),
        done.clone(),
    ));
    let dir = opts.cache.join("stages").join(&lease);
    let result = prepare_and_run(client, opts, &grant, &dir, &flags, lease_period, shutdown).await;
    if flags.canceled() || flags.lost() {
        tracing::warn!(stage = %grant.stage, canceled = flags.canceled(), lost = flags.lost(),
                       "stage stopped: the lease has ended");
    } else {
        report(client, &grant, result, lease_period, shutdown).await;
    }
    done.cancel();
    let _ = beat.await;
    if let Err(e) = std::fs::remove_dir_all(&dir) {
        if e.kind() != std::io::ErrorKind::NotFound {
            tracing::warn!(dir = %dir.display(), error = %e, "removing the stage directory");
        }
    }
}

/// Tells the server how the stage ended: uploads its outputs and completes, or fails it.
async fn report(
    client: &Client,
    grant: &Grant,
    result: Result<Vec<Output>, StageError>,
    lease_period: Duration,
    shutdown: &CancellationToken,
) {
    let lease = &grant.lease_id;
    let deadline = Some(Instant::now() + lease_period);
    let outputs = match result {
        Ok(outputs) => outputs,
        Err(_) if shutdown.is_cancelled() => {
            tracing::warn!(stage = %grant.stage,
                           "shutting down; the lease is left to expire and the stage resumes elsewhere");
            return;
        }
        Err(e) => {
            let retryable = matches!(e, StageError::Runtime(_));
            tracing::error!(error = %e, stage = %grant.stage, retryable, "stage failed");
            let msg = e.to_string();
            if let Err(e) = retry("failing", deadline, None, || {
                client.fail(lease, retryable, &msg)
            })
            .await
            {
                tracing::error!(error = %e, "reporting the failure failed");
            }
            return;
        }
    };
    for o in &outputs {
        if let Err(e) = upload(
            client,
            lease,
            o.kind,
            &o.model,
            o.iteration,
            &o.file,
            deadline,
        )
        .await
        {
            tracing::error!(error = %e, model = %o.model, kind = o.kind.as_str(), "upload failed");
            let msg = format!(
                "uploading the {} checkpoint of {}: {e}",
                o.kind.as_str(),
                o.model
            );
            if let Err(e) =
                retry("failing", deadline, None, || client.fail(lease, true, &msg)).await
            {
                tracing::error!(error = %e, "reporting the failure failed");
            }
            return;
        }
    }
    match retry("completing", deadline, None, || client.complete(lease)).await {
        Ok(o) => tracing::info!(stage = %grant.stage, status = %o.status, "stage completed"),
        Err(e) => tracing::error!(error = %e, stage = %grant.stage, "completing the stage failed"),
    }
}

async fn upload(
    client: &Client,
    lease: &str,
    kind: CheckpointKind,
    model: &str,
    iteration: usize,
    file: &Path,
    deadline: Option<Instant>,
) -> ClientResult<Checkpoint> {
    let f = file.to_path_buf();
    let sha = tokio::task::spawn_blocking(move || sha256_file(&f))
        .await
        .map_err(std::io::Error::other)
        .and_then(|r| r)
        .map_err(|source| ClientError::Io {
            path: file.to_path_buf(),
            source,
        })?;
    retry("uploading a checkpoint", deadline, None, || {
        client.upload_checkpoint(lease, kind, model, iteration, &sha, file)
    })
    .await
}

async fn prepare_and_run(
    client: &Client,
    opts: &WorkerOptions,
    grant: &Grant,
    dir: &Path,
    flags: &Arc<Flags>,
    lease_period: Duration,
    shutdown: &CancellationToken,
) -> Result<Vec<Output>, StageError> {
    let config: StageConfig = serde_json::from_value(grant.config.clone())
        .map_err(|e| StageError::Config(format!("the stage's config does not parse: {e}")))?;
    let kind = parse_kind(&grant.kind)
        .ok_or_else(|| StageError::Config(format!("unknown stage kind {:?}", grant.kind)))?;
    let runtime = |e: ClientError| StageError::Runtime(anyhow::Error::new(e));
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir)
        .map_err(|e| StageError::Runtime(anyhow::anyhow!("creating {}: {e}", dir.display())))?;
    let mut inputs = HashMap::new();
    for c in &grant.inputs {
        let path = fetch_blob(client, &opts.cache, c, Instant::now() + lease_period)
            .await
            .map_err(runtime)?;
        inputs.insert(c.model.clone(), path);
    }
    // The server names what this attempt continues from: per learning model its resume
    // checkpoint and the best checkpoint as of that iteration, which the runner hands on if
    // nothing better comes (an earlier attempt's stage directory is gone).
    for c in &grant.resume {
        let blob = fetch_blob(client, &opts.cache, c, Instant::now() + lease_period)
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
        cache: opts.cache.clone(),
        data_root: opts.data_root.clone(),
        resumed,
    };
    if shutdown.is_cancelled() {
        return Err(StageError::Runtime(anyhow::anyhow!(
            "shut down before the stage started"
        )));
    }
    let mut reporter = WorkerReporter {
        rt: Handle::current(),
        client: client.clone(),
        lease: grant.lease_id.clone(),
        flags: flags.clone(),
        shutdown: shutdown.clone(),
        buffer: Vec::new(),
        last_flush: Instant::now(),
        lease_period,
        reported: false,
        uploaded: HashMap::new(),
    };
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

/// How long a model's decision steps are timed for its `{model}/fps` point, in seconds.
const FPS_SECONDS: f64 = 0.5;

/// Measured decision steps per second at batch 1, by model config (as JSON). FPS depends only on
/// the architecture, not the weights, so each architecture is timed once per worker process: a
/// chain whose models share a preset, or a model that several stages output, measures once.
static FPS_BY_CONFIG: LazyLock<Mutex<HashMap<String, f64>>> = LazyLock::new(Default::default);

/// Decision steps per second at batch 1 of the architecture `cfg` on this machine, timed on
/// first use (see [`FPS_BY_CONFIG`]).
fn measured_fps(cfg: &AgentConfig) -> anyhow::Result<f64> {
    let key = serde_json::to_string(cfg)?;
    let cached = FPS_BY_CONFIG
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .get(&key)
        .copied();
    if let Some(fps) = cached {
        return Ok(fps);
    }
    let fps = steps_per_second(cfg, 1, FPS_SECONDS)?;
    FPS_BY_CONFIG
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .insert(key, fps);
    Ok(fps)
}

/// After a stage has finished, for every model it outputs (those whose best checkpoints are
/// uploaded): sends `{model}/fps` (decision steps per second at batch 1, measured on this worker)
/// and `{model}/params_m` (parameters in millions) at the stage's last iteration, through the
/// reporter like any other metric, so they are flushed before the lease is completed.
///
/// The server's dashboard reads these points from its database for the models' speed and size:
/// the server has no candle, so it cannot time a model itself. Informational only: a model that
/// cannot be measured is logged and skipped, never failing a stage that trained fine.
fn report_model_costs(outputs: &[Output], iteration: usize, reporter: &mut WorkerReporter) {
    if reporter.flags.lost() || reporter.flags.canceled() {
        return;
    }
    let mut points = Vec::new();
    for o in outputs.iter().filter(|o| o.kind == CheckpointKind::Best) {
        let measured = read_config(&o.file)
            .map_err(anyhow::Error::new)
            .and_then(|cfg| {
                let gflops = flops_per_step(&cfg, PAPER_SETTING).total() as f64 / 1e9;
                Ok((measured_fps(&cfg)?, cfg.param_count(), gflops))
            });
        let (fps, params, gflops) = match measured {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!(model = %o.model, error = %e, "measuring the model's FPS failed");
                continue;
            }
        };
        tracing::info!(model = %o.model, fps, "model timed");
        let costs = [
            ("fps", fps),
            ("params_m", params as f64 / 1e6),
            ("gflops", gflops),
        ];
        for (metric, value) in costs {
            points.push(MetricPoint {
                iteration,
                key: format!("{}/{metric}", o.model),
                value,
            });
        }
    }
    if let Err(e) = reporter.metrics(&points) {
        tracing::warn!(error = %e, "sending the models' FPS failed");
    }
}

/// After a stage has finished: its `peak_rss_mib`, the worker process's peak resident memory
/// while the stage ran (the peak is reset when it starts), so a lab sees what a stage needs
/// before it sizes machines. Informational, like the costs.
fn report_peak_rss(iteration: usize, reporter: &mut WorkerReporter) {
    let Some(mib) = peak_rss_mib() else {
        return;
    };
    let point = MetricPoint {
        iteration,
        key: "peak_rss_mib".into(),
        value: mib,
    };
    if let Err(e) = reporter.metrics(&[point]) {
        tracing::warn!(error = %e, "sending the stage's peak memory failed");
    }
}

async fn heartbeat(
    client: Client,
    lease: String,
    every: Duration,
    lease_period: Duration,
    flags: Arc<Flags>,
    done: CancellationToken,
) {
    let mut last_ok = Instant::now();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(every) => {}
            _ = done.cancelled() => return,
        }
        let beat = tokio::select! {
            r = client.heartbeat(&lease) => r,
            _ = done.cancelled() => return,
        };
        match beat {
            Ok(reply) if reply.cancel => {
                tracing::warn!(lease = %lease, "the server canceled the stage");
                flags.canceled.store(true, Ordering::Relaxed);
                return;
            }
            Ok(_) => last_ok = Instant::now(),
            Err(e) if e.is_stale_lease() => {
                tracing::warn!(lease = %lease, error = %e, "lease lost");
                flags.lost.store(true, Ordering::Relaxed);
                return;
            }
            Err(e) => {
                if last_ok.elapsed() >= lease_period {
                    tracing::error!(lease = %lease, error = %e,
                                    "no heartbeat got through for a whole lease period; stopping");
                    flags.lost.store(true, Ordering::Relaxed);
                    return;
                }
                tracing::warn!(lease = %lease, error = %e, "heartbeat failed");
            }
        }
    }
}

/// Points per metrics request; the server takes at most 10 000.
const BATCH: usize = 500;
const FLUSH_EVERY: Duration = Duration::from_secs(1);
/// Points kept while the server cannot be reached; beyond this the oldest are dropped.
const MAX_BUFFER: usize = 100_000;

/// The runner's side of the lease: forwards to the server, blocking on the async client.
struct WorkerReporter {
    rt: Handle,
    client: Client,
    lease: String,
    flags: Arc<Flags>,
    shutdown: CancellationToken,
    buffer: Vec<Point>,
    last_flush: Instant,
    lease_period: Duration,
    /// Whether a point was reported yet: the first one's iteration is logged, which shows
    /// where a resumed stage picked up.
    reported: bool,
    /// The sha256 of the newest best checkpoint this lease uploaded, per model.
    uploaded: HashMap<String, String>,
}

impl WorkerReporter {
    /// Sends the buffered points. Keeps them when the server cannot be reached (the next flush
    /// tries again); drops them when the lease is gone or the server refuses them.
    fn flush(&mut self) {
        self.last_flush = Instant::now();
        if self.flags.lost() || self.flags.canceled() {
            self.buffer.clear();
            return;
        }
        while !self.buffer.is_empty() {
            let n = self.buffer.len().min(5_000);
            let deadline = Some(Instant::now() + self.lease_period);
            let (client, lease, batch) = (&self.client, &self.lease, &self.buffer[..n]);
            let r = self
                .rt
                .block_on(retry("sending metrics", deadline, None, || {
                    client.metrics(lease, batch)
                }));
            match r {
                Ok(()) => {
                    self.buffer.drain(..n);
                }
                Err(e) if e.is_stale_lease() => {
                    tracing::warn!(error = %e, "lease lost while sending metrics");
                    self.flags.lost.store(true, Ordering::Relaxed);
                    self.buffer.clear();
                }
                Err(e) if e.is_transient() => {
                    tracing::warn!(error = %e, kept = self.buffer.len(), "metrics not sent yet");
                    if self.buffer.len() > MAX_BUFFER {
                        let extra = self.buffer.len() - MAX_BUFFER;
                        self.buffer.drain(..extra);
                    }
                    return;
                }
                Err(e) => {
                    tracing::error!(error = %e, points = n, "the server refused metrics; dropped");
                    self.buffer.drain(..n);
                }
            }
        }
    }
}

impl WorkerReporter {
    /// Whether `o` is a best checkpoint this lease has uploaded already, byte for byte.
    fn uploaded_already(&self, o: &Output) -> bool {
        o.kind == CheckpointKind::Best
            && self
                .uploaded
                .get(&o.model)
                .is_some_and(|sha| sha256_file(&o.file).is_ok_and(|s| &s == sha))
    }
}

impl Reporter for WorkerReporter {
    fn metrics(&mut self, points: &[MetricPoint]) -> anyhow::Result<()> {
        if let (false, Some(first)) = (self.reported, points.first()) {
            self.reported = true;
            tracing::info!(
                first_iteration = first.iteration,
                "first metrics of this lease"
            );
        }
        self.buffer.extend(points.iter().map(|p| Point {
            iteration: i64::try_from(p.iteration).unwrap_or(i64::MAX),
            key: p.key.clone(),
            value: p.value,
        }));
        if self.buffer.len() >= BATCH || self.last_flush.elapsed() >= FLUSH_EVERY {
            self.flush();
        }
        Ok(())
    }

    /// Uploads resume and best checkpoints right away (the runner overwrites the file next
    /// time): the server then holds every best any attempt reached, and an attempt that
    /// continues elsewhere gets the best its resume checkpoint's record names. Last is
    /// uploaded from the stage's outcome once it has finished.
    fn checkpoint(
        &mut self,
        model: &str,
        kind: CheckpointKind,
        iteration: usize,
        file: &Path,
    ) -> anyhow::Result<()> {
        if kind == CheckpointKind::Last {
            return Ok(());
        }
        if self.flags.lost() || self.flags.canceled() {
            return Ok(());
        }
        // Metrics first: a stage resumed elsewhere then has every point up to this iteration.
        self.flush();
        let deadline = Some(Instant::now() + self.lease_period);
        let r = self.rt.block_on(upload(
            &self.client,
            &self.lease,
            kind,
            model,
            iteration,
            file,
            deadline,
        ));
        match r {
            Ok(c) => {
                if kind == CheckpointKind::Best {
                    self.uploaded.insert(model.to_string(), c.sha256.clone());
                }
                tracing::info!(model, iteration, checkpoint = %c.id,
                               "{} checkpoint uploaded", kind.as_str())
            }
            Err(e) if e.is_stale_lease() => {
                tracing::warn!(error = %e, "lease lost while uploading");
                self.flags.lost.store(true, Ordering::Relaxed);
            }
            // N.B. not fatal: training goes on, and the next resume checkpoint may get through;
            // a best that did not get through is uploaded again from the stage's outcome.
            Err(e) => {
                tracing::warn!(error = %e, model, iteration, kind = kind.as_str(),
                               "checkpoint not uploaded")
            }
        }
        Ok(())
    }

    fn progress(&mut self, done: usize, total: usize) {
        tracing::debug!(done, total, "progress");
    }

    fn should_stop(&mut self) -> bool {
        self.flags.lost() || self.flags.canceled() || self.shutdown.is_cancelled()
    }
}
