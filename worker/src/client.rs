//! A typed client for the server's HTTP API: the worker's protocol and the operator's verbs.
//!
//! Every call sends `Authorization: Bearer <token>`. A refusal from the server becomes
//! [`ClientError::Api`] carrying its `{code, message, field}`, so callers can tell a stale
//! lease (409) from a network fault worth retrying ([`ClientError::is_transient`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use reqwest::{Method, RequestBuilder, Response, StatusCode};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use icod_api::checkpoint::CheckpointKind;

use icod_api::evaluation::{Assignment, Scores};
use icod_api::lease::{Checkpoint, Grant, HeartbeatReply, Point, StageOutcome, Weights};
use icod_api::views::{
    Chain, ChainDetail, ChainPage, ChainWithReport, MetricsReply, Registered, StageEvaluation,
    Worker,
};

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server answered with an error body.
    #[error("{message}")]
    Api {
        status: StatusCode,
        code: String,
        message: String,
        field: Option<String>,
    },
    /// No answer (connection refused, reset, timeout) or an unreadable one.
    #[error("talking to the server: {0}")]
    Http(#[from] reqwest::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A download whose bytes do not hash to what the server said they are.
    #[error("checkpoint {id}: the bytes hash to {got}, not {want}")]
    HashMismatch {
        id: String,
        got: String,
        want: String,
    },
}

impl ClientError {
    /// Worth trying again: the server could not be reached, or it failed on its side (5xx).
    pub fn is_transient(&self) -> bool {
        match self {
            ClientError::Http(e) => !e.is_decode() && !e.is_builder(),
            ClientError::Api { status, .. } => status.is_server_error(),
            ClientError::HashMismatch { .. } => true,
            ClientError::Io { .. } => false,
        }
    }

    /// The lease is no longer this worker's to use (expired, canceled, taken over, or the
    /// server does not know it or says it belongs to another worker): stop working on it.
    pub fn is_stale_lease(&self) -> bool {
        matches!(self, ClientError::Api { status, .. }
            if [StatusCode::CONFLICT, StatusCode::FORBIDDEN, StatusCode::NOT_FOUND]
                .contains(status))
    }

    pub fn status(&self) -> Option<StatusCode> {
        match self {
            ClientError::Api { status, .. } => Some(*status),
            ClientError::Http(e) => e.status(),
            _ => None,
        }
    }
}

pub type ClientResult<T> = Result<T, ClientError>;

/// The head of a failure message (which names the error) within the server's 4 KiB cap.
fn fitting(message: &str) -> &str {
    &message[..message.floor_char_boundary(4000)]
}

/// `file` as a streamed request body, with its length for `Content-Length`.
async fn streamed(file: &Path) -> ClientResult<(u64, reqwest::Body)> {
    let f = tokio::fs::File::open(file).await.map_err(io_err(file))?;
    let len = f.metadata().await.map_err(io_err(file))?.len();
    Ok((
        len,
        reqwest::Body::wrap_stream(tokio_util::io::ReaderStream::new(f)),
    ))
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ClientError + '_ {
    move |source| ClientError::Io {
        path: path.to_path_buf(),
        source,
    }
}

#[derive(Deserialize)]
struct ErrorBody {
    error: ErrorDetail,
}

#[derive(Deserialize)]
struct ErrorDetail {
    code: String,
    message: String,
    field: Option<String>,
}

/// Cheap to clone: the connection pool is shared.
#[derive(Debug, Clone)]
pub struct Client {
    base: String,
    token: String,
    /// The registered worker's key (see [`Client::as_worker`]), sent with every request.
    worker_key: Option<String>,
    http: reqwest::Client,
}

/// Generous for a long poll (the server clamps `wait`), short enough to notice a dead server.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(90);

impl Client {
    /// `base` is the server's root URL, e.g. `http://10.0.0.5:8080`.
    pub fn new(base: &str, token: &str) -> ClientResult<Self> {
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .build()?;
        Ok(Client {
            base: base.trim_end_matches('/').to_string(),
            token: token.to_string(),
            worker_key: None,
            http,
        })
    }

    /// This client, speaking as the registered worker whose key is `key`: the server lets
    /// only the worker a lease was granted to use it.
    pub fn as_worker(&self, key: &str) -> Client {
        Client {
            worker_key: Some(key.to_string()),
            ..self.clone()
        }
    }

    pub fn base(&self) -> &str {
        &self.base
    }

    fn request(&self, method: Method, path: &str) -> RequestBuilder {
        let req = self
            .http
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.token);
        match &self.worker_key {
            Some(key) => req.header("Icod-Worker-Key", key),
            None => req,
        }
    }

    /// Sends, and turns an error status into [`ClientError::Api`].
    async fn send(&self, req: RequestBuilder) -> ClientResult<Response> {
        let resp = req.send().await?;
        let status = resp.status();
        if status.is_success() {
            return Ok(resp);
        }
        let text = resp.text().await.unwrap_or_default();
        Err(match serde_json::from_str::<ErrorBody>(&text) {
            Ok(b) => ClientError::Api {
                status,
                code: b.error.code,
                message: b.error.message,
                field: b.error.field,
            },
            Err(_) => ClientError::Api {
                status,
                code: "http".into(),
                message: format!("HTTP {status}: {}", text.trim()),
                field: None,
            },
        })
    }

    async fn json<T: DeserializeOwned>(&self, req: RequestBuilder) -> ClientResult<T> {
        Ok(self
            .send(req.timeout(REQUEST_TIMEOUT))
            .await?
            .json()
            .await?)
    }

    // --- the worker's protocol ---

    /// Registers as `name`, describing this machine (host, cores, memory, icod version) so
    /// the lab can see where its stages run, with the placement `labels` it offers.
    pub async fn register(
        &self,
        name: &str,
        labels: &BTreeMap<String, String>,
    ) -> ClientResult<Registered> {
        #[derive(Serialize)]
        struct Register<'a> {
            name: &'a str,
            #[serde(skip_serializing_if = "Option::is_none")]
            host: Option<String>,
            #[serde(skip_serializing_if = "Option::is_none")]
            cores: Option<usize>,
            #[serde(skip_serializing_if = "Option::is_none")]
            memory_mib: Option<u64>,
            version: &'static str,
            #[serde(skip_serializing_if = "BTreeMap::is_empty")]
            labels: &'a BTreeMap<String, String>,
        }
        let body = Register {
            name,
            host: host_name(),
            cores: std::thread::available_parallelism().ok().map(|n| n.get()),
            memory_mib: memory_mib(),
            version: env!("CARGO_PKG_VERSION"),
            labels,
        };
        self.json(
            self.request(Method::POST, "/api/v1/workers/register")
                .json(&body),
        )
        .await
    }

    /// Long-polls for up to `wait`; `None` when nothing became ready.
    pub async fn lease(&self, worker_id: &str, wait: Duration) -> ClientResult<Option<Grant>> {
        let req = self
            .request(
                Method::POST,
                &format!("/api/v1/workers/{worker_id}/lease?wait={}", wait.as_secs()),
            )
            .timeout(wait + Duration::from_secs(30));
        let resp = self.send(req).await?;
        if resp.status() == StatusCode::NO_CONTENT {
            return Ok(None);
        }
        Ok(Some(resp.json().await?))
    }

    /// Long-polls for up to `wait` as a worker that also scores candidates: a stage or an
    /// evaluation; `None` when nothing became ready.
    pub async fn assignment(
        &self,
        worker_id: &str,
        wait: Duration,
    ) -> ClientResult<Option<Assignment>> {
        let req = self
            .request(
                Method::POST,
                &format!(
                    "/api/v1/workers/{worker_id}/lease?wait={}&evaluations=true",
                    wait.as_secs()
                ),
            )
            .timeout(wait + Duration::from_secs(30));
        let resp = self.send(req).await?;
        if resp.status() == StatusCode::NO_CONTENT {
            return Ok(None);
        }
        Ok(Some(resp.json().await?))
    }

    /// Renews what the heartbeat path `path` names (a lease's or an evaluation's).
    pub async fn heartbeat_at(&self, path: &str) -> ClientResult<HeartbeatReply> {
        self.json(self.request(Method::POST, path)).await
    }

    pub async fn heartbeat(&self, lease_id: &str) -> ClientResult<HeartbeatReply> {
        self.heartbeat_at(&format!("/api/v1/leases/{lease_id}/heartbeat"))
            .await
    }

    /// Streams a candidate checkpoint of a lease (`sha256` is its hash), to be scored on
    /// `splits` by whichever worker is idle; returns the evaluations queued for it.
    pub async fn upload_candidate(
        &self,
        lease_id: &str,
        model: &str,
        iteration: usize,
        splits: &[String],
        sha256: &str,
        file: &Path,
    ) -> ClientResult<Vec<String>> {
        #[derive(Deserialize)]
        struct Queued {
            evaluations: Vec<String>,
        }
        let (len, body) = streamed(file).await?;
        let req = self
            .request(
                Method::PUT,
                &format!("/api/v1/leases/{lease_id}/candidates"),
            )
            .query(&[
                ("model", model),
                ("sha256", sha256),
                ("iteration", &iteration.to_string()),
                ("splits", &splits.join(",")),
            ])
            .header(reqwest::header::CONTENT_LENGTH, len)
            .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
            .body(body);
        let queued: Queued = self.send(req).await?.json().await?;
        Ok(queued.evaluations)
    }

    /// Reports an evaluation's scores.
    pub async fn evaluation_result(
        &self,
        id: &str,
        scores: &Scores,
    ) -> ClientResult<StageEvaluation> {
        self.json(
            self.request(Method::POST, &format!("/api/v1/evaluations/{id}/result"))
                .json(scores),
        )
        .await
    }

    /// Reports that an evaluation failed here (the server queues it again or gives it up).
    pub async fn evaluation_fail(&self, id: &str, message: &str) -> ClientResult<StageEvaluation> {
        #[derive(Serialize)]
        struct Fail<'a> {
            message: &'a str,
        }
        self.json(
            self.request(Method::POST, &format!("/api/v1/evaluations/{id}/fail"))
                .json(&Fail {
                    message: fitting(message),
                }),
        )
        .await
    }

    pub async fn metrics(&self, lease_id: &str, points: &[Point]) -> ClientResult<()> {
        #[derive(Serialize)]
        struct Batch<'a> {
            points: &'a [Point],
        }
        let _: serde_json::Value = self
            .json(
                self.request(Method::POST, &format!("/api/v1/leases/{lease_id}/metrics"))
                    .json(&Batch { points }),
            )
            .await?;
        Ok(())
    }

    /// Streams `file` to the server; `sha256` is its hash (see [`sha256_file`]).
    pub async fn upload_checkpoint(
        &self,
        lease_id: &str,
        kind: CheckpointKind,
        model: &str,
        iteration: usize,
        sha256: &str,
        file: &Path,
    ) -> ClientResult<Checkpoint> {
        let (len, body) = streamed(file).await?;
        let req = self
            .request(
                Method::PUT,
                &format!("/api/v1/leases/{lease_id}/checkpoints"),
            )
            .query(&[
                ("kind", kind.as_str()),
                ("model", model),
                ("sha256", sha256),
                ("iteration", &iteration.to_string()),
            ])
            .header(reqwest::header::CONTENT_LENGTH, len)
            .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
            .body(body);
        Ok(self.send(req).await?.json().await?)
    }

    /// Uploads a weights file for a model to start from (`models.X.init`), streaming it; the
    /// server keeps it only if it hashes to `sha256`. Returns the id to put in the spec.
    pub async fn upload_weights(&self, file: &Path, sha256: &str) -> ClientResult<Weights> {
        let (len, body) = streamed(file).await?;
        let name = file
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "weights".into());
        let req = self
            .request(Method::POST, "/api/v1/weights")
            .query(&[("name", name.as_str()), ("sha256", sha256)])
            .header(reqwest::header::CONTENT_LENGTH, len)
            .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
            .body(body);
        Ok(self.send(req).await?.json().await?)
    }

    pub async fn complete(&self, lease_id: &str) -> ClientResult<StageOutcome> {
        self.json(self.request(Method::POST, &format!("/api/v1/leases/{lease_id}/complete")))
            .await
    }

    pub async fn fail(
        &self,
        lease_id: &str,
        retryable: bool,
        message: &str,
    ) -> ClientResult<StageOutcome> {
        #[derive(Serialize)]
        struct Failure<'a> {
            retryable: bool,
            message: &'a str,
        }
        self.json(
            self.request(Method::POST, &format!("/api/v1/leases/{lease_id}/fail"))
                .json(&Failure {
                    retryable,
                    message: fitting(message),
                }),
        )
        .await
    }

    /// Downloads a checkpoint's bytes to `dest` (through a temporary file next to it, renamed
    /// only once the hash matches `sha256`).
    pub async fn download_checkpoint(
        &self,
        id: &str,
        sha256: &str,
        dest: &Path,
    ) -> ClientResult<()> {
        self.download_blob(&format!("/api/v1/checkpoints/{id}/blob"), id, sha256, dest)
            .await
    }

    /// Downloads the bytes at `path` (a checkpoint's or uploaded weights' blob, `id`) to
    /// `dest`, verifying they hash to `sha256`; nothing is left at `dest` if they do not.
    pub async fn download_blob(
        &self,
        path: &str,
        id: &str,
        sha256: &str,
        dest: &Path,
    ) -> ClientResult<()> {
        let mut resp = self.send(self.request(Method::GET, path)).await?;
        let tmp = dest.with_extension(format!("partial-{}", std::process::id()));
        let mut out = tokio::fs::File::create(&tmp).await.map_err(io_err(&tmp))?;
        let mut hasher = Sha256::new();
        let result = async {
            while let Some(chunk) = resp.chunk().await? {
                hasher.update(&chunk);
                out.write_all(&chunk).await.map_err(io_err(&tmp))?;
            }
            out.flush().await.map_err(io_err(&tmp))?;
            drop(out);
            let got = hex::encode(hasher.finalize());
            if got != sha256 {
                return Err(ClientError::HashMismatch {
                    id: id.to_string(),
                    got,
                    want: sha256.to_string(),
                });
            }
            tokio::fs::rename(&tmp, dest).await.map_err(io_err(dest))
        }
        .await;
        if result.is_err() {
            let _ = tokio::fs::remove_file(&tmp).await;
        }
        result
    }

    pub async fn stage_checkpoints(&self, stage_id: &str) -> ClientResult<Vec<Checkpoint>> {
        self.json(self.request(
            Method::GET,
            &format!("/api/v1/stages/{stage_id}/checkpoints"),
        ))
        .await
    }

    // --- chains ---

    /// Submits a chain spec (as JSON: the server validates it again).
    pub async fn submit(&self, spec: &impl Serialize) -> ClientResult<ChainDetail> {
        self.json(self.request(Method::POST, "/api/v1/chains").json(spec))
            .await
    }

    /// The newest chains, at most `limit`.
    pub async fn chains(&self, limit: u32) -> ClientResult<Vec<Chain>> {
        let page: ChainPage = self
            .json(self.request(Method::GET, &format!("/api/v1/chains?limit={limit}")))
            .await?;
        Ok(page.chains)
    }

    /// Every chain (with `tag`, every chain whose spec carries it), newest first, page by page.
    pub async fn all_chains(&self, tag: Option<&str>) -> ClientResult<Vec<Chain>> {
        let mut all = Vec::new();
        let mut cursor: Option<String> = None;
        loop {
            let mut query: Vec<(&str, &str)> = vec![("limit", "200")];
            if let Some(tag) = tag {
                query.push(("tag", tag));
            }
            if let Some(c) = &cursor {
                query.push(("cursor", c));
            }
            let request = self.request(Method::GET, "/api/v1/chains").query(&query);
            let page: ChainPage = self.json(request).await?;
            all.extend(page.chains);
            match page.next_cursor {
                Some(next) => cursor = Some(next),
                None => return Ok(all),
            }
        }
    }

    pub async fn chain(&self, id: &str) -> ClientResult<ChainDetail> {
        self.json(self.request(Method::GET, &format!("/api/v1/chains/{id}")))
            .await
    }

    /// The chain with its report tables (the same request as [`Client::chain`], read whole).
    pub async fn chain_report(&self, id: &str) -> ClientResult<ChainWithReport> {
        self.json(self.request(Method::GET, &format!("/api/v1/chains/{id}")))
            .await
    }

    pub async fn cancel(&self, id: &str) -> ClientResult<ChainDetail> {
        self.json(self.request(Method::POST, &format!("/api/v1/chains/{id}/cancel")))
            .await
    }

    pub async fn retry(&self, id: &str) -> ClientResult<ChainDetail> {
        self.json(self.request(Method::POST, &format!("/api/v1/chains/{id}/retry")))
            .await
    }

    /// The registered workers, most recently seen first.
    pub async fn workers(&self) -> ClientResult<Vec<Worker>> {
        self.json(self.request(Method::GET, "/api/v1/workers"))
            .await
    }

    /// Unpauses a paused chain.
    pub async fn resume(&self, id: &str) -> ClientResult<ChainDetail> {
        self.json(self.request(Method::POST, &format!("/api/v1/chains/{id}/resume")))
            .await
    }

    /// Opens the Server-Sent Events stream; read it with [`Response::chunk`].
    ///
    /// N.B. no request timeout: the stream is meant to stay open (the server sends keep-alive
    /// comments).
    pub async fn events(&self) -> ClientResult<Response> {
        self.send(
            self.request(Method::GET, "/api/v1/events")
                .header(reqwest::header::ACCEPT, "text/event-stream"),
        )
        .await
    }

    /// A stage's metric series for `keys` (all when empty), downsampled to `max_points` each.
    pub async fn stage_metrics(
        &self,
        stage_id: &str,
        keys: &[&str],
        max_points: usize,
    ) -> ClientResult<MetricsReply> {
        let mut req = self
            .request(Method::GET, &format!("/api/v1/stages/{stage_id}/metrics"))
            .query(&[("max_points", max_points.to_string())]);
        if !keys.is_empty() {
            req = req.query(&[("keys", keys.join(","))]);
        }
        self.json(req).await
    }
}

/// The sha256 of a file, hex: what the server names blobs by. Blocking: call it off the async
/// threads (or on a small file).
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut f, &mut hasher)?;
    Ok(hex::encode(hasher.finalize()))
}

/// This machine's host name (Linux: /etc/hostname, else `$HOSTNAME`).
fn host_name() -> Option<String> {
    std::fs::read_to_string("/etc/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty() && h.chars().count() <= 128)
}

/// Total memory in MiB from /proc/meminfo (Linux); `None` elsewhere.
fn memory_mib() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib: u64 = info
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib / 1024).filter(|&m| m > 0)
}
