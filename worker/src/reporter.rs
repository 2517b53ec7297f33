//! The runner's side of a lease: a [`Reporter`] that forwards metrics and checkpoints to the
//! server, blocking on the async client. Metrics are batched (every second or 500 points);
//! resume and best checkpoints, and candidates for validation elsewhere, are uploaded before
//! the runner goes on.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use icod_distill::train::{CheckpointKind, MetricPoint, Reporter};
use tokio::runtime::Handle;
use tokio_util::sync::CancellationToken;

use crate::client::{sha256_file, Client, ClientError};
use crate::heartbeat::Flags;
use crate::retry::retry;
use crate::transfer::{upload, Output};
use icod_api::lease::Point;

/// Points per metrics request; the server takes at most 10 000.
const BATCH: usize = 500;
const FLUSH_EVERY: Duration = Duration::from_secs(1);
/// Points kept while the server cannot be reached; beyond this the oldest are dropped.
const MAX_BUFFER: usize = 100_000;

/// The runner's side of the lease: forwards to the server, blocking on the async client.
pub(crate) struct WorkerReporter {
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
    /// Whether idle workers score this stage's candidates (issue 19) rather than the runner.
    elsewhere: bool,
}

impl WorkerReporter {
    pub(crate) fn new(
        client: Client,
        lease: String,
        flags: Arc<Flags>,
        shutdown: CancellationToken,
        lease_period: Duration,
    ) -> Self {
        Self {
            rt: Handle::current(),
            client,
            lease,
            flags,
            shutdown,
            buffer: Vec::new(),
            last_flush: Instant::now(),
            lease_period,
            reported: false,
            uploaded: HashMap::new(),
            elsewhere: true,
        }
    }

    /// Whether the runner leaves validation to idle workers (the default) or validates in
    /// place.
    pub(crate) fn validating_elsewhere(mut self, elsewhere: bool) -> Self {
        self.elsewhere = elsewhere;
        self
    }

    /// Whether the lease has ended (canceled or lost): nothing more is worth sending.
    pub(crate) fn lease_ended(&self) -> bool {
        self.flags.lost() || self.flags.canceled()
    }

    /// Sends the buffered points. Keeps them when the server cannot be reached (the next flush
    /// tries again); drops them when the lease is gone or the server refuses them.
    pub(crate) fn flush(&mut self) {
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
                    self.flags.set_lost();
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
    pub(crate) fn uploaded_already(&self, o: &Output) -> bool {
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
                self.flags.set_lost();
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

    /// Idle workers score the candidates (issue 19): this one goes on training.
    fn validates_elsewhere(&self) -> bool {
        self.elsewhere
    }

    /// Uploads the candidate right away (the runner overwrites the file at the next
    /// validation point). Metrics go first, so the series is whole up to its iteration. An
    /// upload that does not get through costs that validation point, not the stage.
    fn candidate(
        &mut self,
        model: &str,
        iteration: usize,
        file: &Path,
        splits: &[String],
    ) -> anyhow::Result<()> {
        if self.lease_ended() {
            return Ok(());
        }
        self.flush();
        let deadline = Some(Instant::now() + self.lease_period);
        let (client, lease) = (&self.client, &self.lease);
        let r = self.rt.block_on(async {
            let sha256 = sha256_file(file).map_err(|source| ClientError::Io {
                path: file.to_path_buf(),
                source,
            })?;
            retry("uploading a candidate", deadline, None, || {
                client.upload_candidate(lease, model, iteration, splits, &sha256, file)
            })
            .await
        });
        match r {
            Ok(queued) => tracing::info!(
                model,
                iteration,
                evaluations = queued.len(),
                "candidate uploaded; its evaluations are queued"
            ),
            Err(e) if e.is_stale_lease() => {
                tracing::warn!(error = %e, "lease lost while uploading a candidate");
                self.flags.set_lost();
            }
            Err(e) => tracing::warn!(error = %e, model, iteration,
                                     "candidate not uploaded: this validation point is lost"),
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
