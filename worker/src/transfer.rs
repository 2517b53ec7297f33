//! Checkpoints between the worker and the server: downloads into the blob cache, uploads of a
//! stage's outputs.

use std::path::{Path, PathBuf};
use std::time::Instant;

use icod_api::checkpoint::CheckpointKind;

use crate::client::{sha256_file, Client, ClientError, ClientResult};
use crate::retry::retry;
use icod_api::lease::{Checkpoint, InitWeights};

/// A file to upload once the stage has finished.
pub(crate) struct Output {
    pub model: String,
    pub kind: CheckpointKind,
    /// The iteration it holds the weights of.
    pub iteration: usize,
    pub file: PathBuf,
}

/// Downloads a checkpoint into the blob cache unless it is there already; returns its path.
/// Gives up at `deadline`: by then the lease is gone anyway.
pub(crate) async fn fetch_blob(
    client: &Client,
    cache: &Path,
    c: &Checkpoint,
    deadline: Instant,
) -> ClientResult<PathBuf> {
    let blob = format!("/api/v1/checkpoints/{}/blob", c.id);
    fetch_into_cache(client, cache, &blob, &c.id, &c.sha256, deadline).await
}

/// [`fetch_blob`] for the weights a model starts from (a checkpoint's or an upload's).
pub(crate) async fn fetch_init(
    client: &Client,
    cache: &Path,
    w: &InitWeights,
    deadline: Instant,
) -> ClientResult<PathBuf> {
    fetch_into_cache(client, cache, &w.blob, &w.id, &w.sha256, deadline).await
}

/// The blob at the server's `blob` path, cached by its sha256.
pub(crate) async fn fetch_into_cache(
    client: &Client,
    cache: &Path,
    blob: &str,
    id: &str,
    sha256: &str,
    deadline: Instant,
) -> ClientResult<PathBuf> {
    let path = cache.join("blobs").join(format!("{sha256}.safetensors"));
    if path.is_file() {
        let p = path.clone();
        let sha = tokio::task::spawn_blocking(move || sha256_file(&p))
            .await
            .map_err(|e| ClientError::Io {
                path: path.clone(),
                source: std::io::Error::other(e),
            })?;
        if sha.as_deref().ok() == Some(sha256) {
            return Ok(path);
        }
        tracing::warn!(file = %path.display(), "cached checkpoint does not match its hash; fetching again");
    }
    retry("downloading a checkpoint", Some(deadline), None, || {
        client.download_blob(blob, id, sha256, &path)
    })
    .await?;
    Ok(path)
}

/// Hashes `file` and uploads it as the `kind` checkpoint of `model`, retrying until `deadline`.
pub(crate) async fn upload(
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
