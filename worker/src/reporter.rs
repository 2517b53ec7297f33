//! The runner's side of a lease: a [`Reporter`] that forwards metrics and checkpoints to the
//! server, blocking on the async client. Metrics are batched (every second or 500 points);
//! resume and best checkpoints, and candidates for validation elsewhere, are uploaded before
//! the runner goes on.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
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
    /// Candidates the server could not take yet (it answered with server errors until the
    /// retries' deadline), oldest first, each a copy of its file: the runner overwrites the
    /// original at the next validation point. Sent before the next candidate and before the
    /// lease completes.
    pending: Vec<Candidate>,
}

/// A candidate checkpoint to upload: its model, iteration, file and the splits to score it on.
#[derive(Debug)]
struct Candidate {
    model: String,
    iteration: usize,
    file: PathBuf,
    sha256: String,
    splits: Vec<String>,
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
            pending: Vec::new(),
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

    /// Uploads `candidate`, retrying the server's transient failures until `deadline`; a stale
    /// lease ends the lease here.
    fn upload_candidate(
        &self,
        candidate: &Candidate,
        deadline: Instant,
    ) -> Result<(), ClientError> {
        let (client, lease) = (&self.client, &self.lease);
        let r = self
            .rt
            .block_on(retry("uploading a candidate", Some(deadline), None, || {
                client.upload_candidate(
                    lease,
                    &candidate.model,
                    candidate.iteration,
                    &candidate.splits,
                    &candidate.sha256,
                    &candidate.file,
                )
            }));
        match r {
            Ok(queued) => {
                tracing::info!(
                    model = candidate.model,
                    iteration = candidate.iteration,
                    evaluations = queued.len(),
                    "candidate uploaded; its evaluations are queued"
                );
                Ok(())
            }
            Err(e) => {
                if e.is_stale_lease() {
                    tracing::warn!(error = %e, "lease lost while uploading a candidate");
                    self.flags.set_lost();
                }
                Err(e)
            }
        }
    }

    /// Copies the candidate's file aside (`pending-candidates/` beside it) and queues it for
    /// [`WorkerReporter::send_pending_candidates`].
    fn keep_for_later(&mut self, model: &str, iteration: usize, file: &Path, splits: &[String]) {
        let kept = (|| -> std::io::Result<Candidate> {
            let dir = file
                .parent()
                .unwrap_or(Path::new("."))
                .join("pending-candidates");
            std::fs::create_dir_all(&dir)?;
            let copy = dir.join(format!("{model}.{iteration}.safetensors"));
            std::fs::copy(file, &copy)?;
            Ok(Candidate {
                model: model.to_string(),
                iteration,
                sha256: sha256_file(&copy).map_err(|e| std::io::Error::other(e.to_string()))?,
                file: copy,
                splits: splits.to_vec(),
            })
        })();
        match kept {
            Ok(candidate) => self.pending.push(candidate),
            Err(e) => tracing::warn!(error = %e, model, iteration,
                                     "candidate not kept: this validation point is lost"),
        }
    }

    /// Sends the candidates kept for later, oldest first, until `deadline`; true when none is
    /// left. Stops at the first the server still cannot take; drops one it refuses, and all of
    /// them when the lease is gone.
    fn send_pending_until(&mut self, deadline: Instant) -> bool {
        while let Some(candidate) = self.pending.first() {
            if self.lease_ended() {
                self.drop_pending("the lease ended");
                return true;
            }
            match self.upload_candidate(candidate, deadline) {
                Ok(()) => {}
                Err(e) if e.is_stale_lease() => {
                    self.drop_pending("the lease ended");
                    return true;
                }
                Err(e) if e.is_transient() => return false,
                Err(e) => tracing::warn!(error = %e, model = candidate.model,
                                         iteration = candidate.iteration,
                                         "the server refused a candidate: this validation point is lost"),
            }
            let sent = self.pending.remove(0);
            let _ = std::fs::remove_file(&sent.file);
        }
        true
    }

    /// Sends the candidates the server could not take yet, before the lease completes (a
    /// completed lease takes no candidate). Those it still cannot take within a lease period
    /// are lost, and said so.
    pub(crate) fn send_pending_candidates(&mut self) {
        if self.pending.is_empty() {
            return;
        }
        if !self.send_pending_until(Instant::now() + self.lease_period) {
            self.drop_pending("the server could not take them before the stage ended");
        }
    }

    fn drop_pending(&mut self, why: &str) {
        for candidate in self.pending.drain(..) {
            tracing::warn!(
                model = candidate.model,
                iteration = candidate.iteration,
                "candidate not uploaded ({why}): this validation point is lost"
            );
            let _ = std::fs::remove_file(&candidate.file);
        }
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
    /// validation point). Metrics go first, so the series is whole up to its iteration, and
    /// so do candidates the server could not take before. One the server still cannot take
    /// is kept for later (see [`WorkerReporter::send_pending_candidates`]); one it refuses
    /// costs that validation point, not the stage.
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
        let deadline = Instant::now() + self.lease_period;
        if !self.send_pending_until(deadline) {
            // The server still fails: this one waits behind the others, without retries.
            self.keep_for_later(model, iteration, file, splits);
            return Ok(());
        }
        let candidate = match sha256_file(file) {
            Ok(sha256) => Candidate {
                model: model.to_string(),
                iteration,
                file: file.to_path_buf(),
                sha256,
                splits: splits.to_vec(),
            },
            Err(e) => {
                tracing::warn!(error = %e, model, iteration,
                               "candidate not readable: this validation point is lost");
                return Ok(());
            }
        };
        match self.upload_candidate(&candidate, deadline) {
            Ok(()) => {}
            Err(e) if e.is_transient() => {
                tracing::warn!(error = %e, model, iteration,
                               "candidate not uploaded yet; kept to send later");
                self.keep_for_later(model, iteration, file, splits);
            }
            Err(e) => tracing::warn!(error = %e, model, iteration,
                                     "the server refused a candidate: this validation point is lost"),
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

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Mutex;

    use axum::body::Bytes;
    use axum::extract::{Query, State};
    use axum::http::StatusCode;
    use axum::routing::put;
    use axum::{Json, Router};
    use sha2::{Digest, Sha256};

    use super::*;

    /// A server whose candidate endpoint fails with 503 for its first `failures` uploads, and
    /// records what it took: (iteration, the sha256 it was told, the sha256 of the bytes).
    #[derive(Default)]
    struct Flaky {
        failures: AtomicUsize,
        took: Mutex<Vec<(usize, String, String)>>,
    }

    async fn candidates(
        State(flaky): State<Arc<Flaky>>,
        Query(q): Query<HashMap<String, String>>,
        body: Bytes,
    ) -> Result<Json<serde_json::Value>, StatusCode> {
        if flaky
            .failures
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1))
            .is_ok()
        {
            return Err(StatusCode::SERVICE_UNAVAILABLE);
        }
        flaky.took.lock().unwrap().push((
            q["iteration"].parse().unwrap(),
            q["sha256"].clone(),
            hex::encode(Sha256::digest(&body)),
        ));
        Ok(Json(serde_json::json!({ "evaluations": ["e"] })))
    }

    async fn serve(flaky: Arc<Flaky>) -> String {
        let app = Router::new()
            .route("/api/v1/leases/{id}/candidates", put(candidates))
            .with_state(flaky);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        tokio::spawn(async move { axum::serve(listener, app).await });
        url
    }

    /// A reporter for lease `lease-1` on `url` whose retries give up after 300 ms.
    fn reporter(url: &str, flags: Arc<Flags>) -> WorkerReporter {
        WorkerReporter::new(
            Client::new(url, "token").unwrap(),
            "lease-1".into(),
            flags,
            CancellationToken::new(),
            Duration::from_millis(300),
        )
    }

    fn sha(bytes: &[u8]) -> String {
        hex::encode(Sha256::digest(bytes))
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_candidate_the_server_cannot_take_yet_is_sent_later_with_its_own_bytes() {
        let flaky = Arc::new(Flaky::default());
        let url = serve(flaky.clone()).await;
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("L.candidate.safetensors");
        let flags = Arc::new(Flags::default());
        let mut reporter = reporter(&url, flags.clone());
        let splits = vec!["val_unseen".to_string()];
        // Iteration 10's upload fails until its deadline; the runner then overwrites the file
        // with iteration 20's candidate, which the server takes, and 10's goes first.
        flaky.failures.store(1000, Ordering::SeqCst);
        let mut reporter = tokio::task::spawn_blocking(move || {
            std::fs::write(&file, b"weights at 10").unwrap();
            reporter.candidate("L", 10, &file, &splits).unwrap();
            assert_eq!(reporter.pending.len(), 1, "kept for later");
            std::fs::write(&file, b"weights at 20").unwrap();
            reporter
        })
        .await
        .unwrap();
        flaky.failures.store(0, Ordering::SeqCst);
        let splits = vec!["val_unseen".to_string()];
        let file = dir.path().join("L.candidate.safetensors");
        let reporter = tokio::task::spawn_blocking(move || {
            reporter.candidate("L", 20, &file, &splits).unwrap();
            reporter
        })
        .await
        .unwrap();
        assert!(reporter.pending.is_empty());
        assert!(!flags.lost());
        let took = flaky.took.lock().unwrap().clone();
        assert_eq!(
            took,
            vec![
                (10, sha(b"weights at 10"), sha(b"weights at 10")),
                (20, sha(b"weights at 20"), sha(b"weights at 20")),
            ]
        );
        let left: Vec<_> = std::fs::read_dir(dir.path().join("pending-candidates"))
            .unwrap()
            .collect();
        assert!(left.is_empty(), "the copy is removed once sent: {left:?}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn candidates_still_pending_are_sent_before_the_lease_completes() {
        let flaky = Arc::new(Flaky::default());
        let url = serve(flaky.clone()).await;
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("B.candidate.safetensors");
        let mut reporter = reporter(&url, Arc::new(Flags::default()));
        flaky.failures.store(1000, Ordering::SeqCst);
        let flaky2 = flaky.clone();
        tokio::task::spawn_blocking(move || {
            let splits = vec!["val_seen".to_string(), "val_unseen".to_string()];
            std::fs::write(&file, b"B at 5").unwrap();
            reporter.candidate("B", 5, &file, &splits).unwrap();
            std::fs::write(&file, b"B at 6").unwrap();
            // The server still fails: 6 waits behind 5 without retrying on its own.
            reporter.candidate("B", 6, &file, &splits).unwrap();
            assert_eq!(reporter.pending.len(), 2);
            flaky2.failures.store(0, Ordering::SeqCst);
            reporter.send_pending_candidates();
            assert!(reporter.pending.is_empty());
        })
        .await
        .unwrap();
        let took: Vec<_> = flaky
            .took
            .lock()
            .unwrap()
            .iter()
            .map(|t| (t.0, t.2.clone()))
            .collect();
        assert_eq!(took, vec![(5, sha(b"B at 5")), (6, sha(b"B at 6"))]);
    }
}
