//! The worker loop: register, long-poll for work, run it, report, repeat. The work is a stage
//! to train, or (issue 19) an evaluation: another stage's candidate checkpoint to score, which
//! the server hands out first, since the stage it belongs to waits for it (`evaluate`).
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
//!
//! The parts, each in its module: this poll loop and the lease's end (`worker`), preparing and
//! running one stage (`job`), the runner's reporter (`reporter`), the heartbeat and the stop
//! flags (`heartbeat`), checkpoint downloads and uploads (`transfer`), retrying (`retry`), the
//! finished models' measured costs (`costs`), and the dataset kept open between jobs
//! (`datasets`).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use crate::client::{Client, ClientError};
use crate::datasets::DatasetCache;
use crate::evaluate::run_evaluation;
use crate::heartbeat::{heartbeat, periods, Flags};
use crate::job::{prepare_and_run, StageError};
use crate::retry::{retry, MAX_BACKOFF};
use crate::transfer::{upload, Output};
use icod_api::evaluation::Assignment;
use icod_api::lease::Grant;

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
    /// Placement labels (`icod worker --label`): key → value, `""` for a bare label.
    pub labels: BTreeMap<String, String>,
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
            anonymous.register(&opts.name, &opts.labels)
        })
        .await
    };
    let mut me = match register().await {
        Ok(w) => w,
        Err(_) if shutdown.is_cancelled() => return Ok(()),
        Err(e) => return Err(e.into()),
    };
    // From here on every request names this worker, so its leases answer to it alone.
    let mut client = anonymous.as_worker(&me.key);
    tracing::info!(id = %me.worker.id, server = %client.base(), "worker registered");
    let mut backoff = Duration::from_millis(250);
    let mut datasets = DatasetCache::default();
    while !shutdown.is_cancelled() {
        let polled = tokio::select! {
            r = client.assignment(&me.worker.id, opts.poll_wait) => r,
            _ = shutdown.cancelled() => break,
        };
        match polled {
            Ok(Some(Assignment::Stage(grant))) => {
                backoff = Duration::from_millis(250);
                run_lease(&client, &opts, grant, &mut datasets, &shutdown).await;
                if opts.once {
                    break;
                }
            }
            Ok(Some(Assignment::Evaluation { evaluation })) => {
                backoff = Duration::from_millis(250);
                run_evaluation(&client, &opts, evaluation, &mut datasets, &shutdown).await;
            }
            Ok(None) => backoff = Duration::from_millis(250),
            Err(e) if e.status() == Some(reqwest::StatusCode::NOT_FOUND) => {
                // The server forgot us (a new database): introduce ourselves again.
                tracing::warn!(error = %e, "the server does not know this worker; registering again");
                me = match register().await {
                    Ok(w) => w,
                    Err(_) if shutdown.is_cancelled() => break,
                    Err(e) => return Err(e.into()),
                };
                client = anonymous.as_worker(&me.key);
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

async fn run_lease(
    client: &Client,
    opts: &WorkerOptions,
    grant: Grant,
    datasets: &mut DatasetCache,
    shutdown: &CancellationToken,
) {
    let lease = grant.lease_id.clone();
    tracing::info!(lease = %lease, stage = %grant.stage, attempt = grant.attempt, "stage leased");
    let flags = Arc::new(Flags::default());
    let (every, lease_period) = periods(grant.heartbeat_ms);
    let done = CancellationToken::new();
    let beat = tokio::spawn(heartbeat(
        client.clone(),
        format!("/api/v1/leases/{lease}/heartbeat"),
        every,
        lease_period,
        flags.clone(),
        done.clone(),
    ));
    let dir = opts.cache.join("stages").join(&lease);
    let result = prepare_and_run(client, opts, &grant, &dir, &flags, datasets, shutdown).await;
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
