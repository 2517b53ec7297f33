//! Blobs in an S3-compatible bucket (`icod server --blobs s3://bucket/prefix`), through the
//! `object_store` crate.
//!
//! The endpoint and credentials come from the environment, as AWS tools read them:
//! `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY` (and `AWS_SESSION_TOKEN`), `AWS_REGION` or
//! `AWS_DEFAULT_REGION` (default `us-east-1`), and `AWS_ENDPOINT_URL` for a store that is not
//! AWS itself (MinIO, Ceph, moto, …; an `http://` endpoint is allowed as given). Keys are
//! path-style (`endpoint/bucket/key`), which every S3-compatible server understands.
//!
//! An upload streams into a multipart upload at `prefix/tmp/<uuid>` while it is hashed; a
//! body that stops half-way aborts it, so nothing is left. Publishing copies the verified
//! object to its content address `prefix/ab/cdef…` (inside the bucket, no bytes through the
//! server) and deletes the staged one; an upload never published is deleted when dropped.

use std::io;
use std::sync::Arc;

use axum::body::{Body, Bytes};
use futures_util::stream::BoxStream;
use futures_util::StreamExt;
use object_store::aws::AmazonS3Builder;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, WriteMultipart};
use sha2::{Digest, Sha256};

use super::{ReceiveError, Received, Staged};

/// How many parts of one upload may be in flight at once.
const PARTS_IN_FLIGHT: usize = 4;

/// How long the startup check waits for the store (object_store retries within it).
const CONNECT_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// Why `--blobs` cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ObjectStoreError {
    #[error("{url:?} is not an object store URL this server can use: {reason}")]
    Url { url: String, reason: String },
    #[error("cannot reach the blob store {url}: {reason}")]
    Unreachable { url: String, reason: String },
}

#[derive(Debug)]
pub struct ObjectBlobs {
    store: Arc<dyn ObjectStore>,
    /// Keys start with this (no slashes at either end; empty for the bucket's root).
    prefix: String,
    url: String,
}

/// An upload in `prefix/tmp/`, hashed, waiting to be published.
#[derive(Debug)]
pub(super) struct StagedObject {
    store: Arc<dyn ObjectStore>,
    path: ObjectPath,
}

impl StagedObject {
    /// Deletes the staged object in the background (from a `Drop`, which cannot wait).
    pub(super) fn discard(self) {
        if let Ok(runtime) = tokio::runtime::Handle::try_current() {
            runtime.spawn(async move {
                if let Err(e) = self.store.delete(&self.path).await {
                    tracing::warn!(path = %self.path, error = %e, "could not delete a staged upload");
                }
            });
        }
    }
}

/// Splits `s3://bucket/some/prefix` into the bucket and the prefix.
pub fn parse_url(url: &str) -> Result<(String, String), ObjectStoreError> {
    let refuse = |reason: &str| ObjectStoreError::Url {
        url: url.to_string(),
        reason: reason.to_string(),
    };
    let rest = url.strip_prefix("s3://").ok_or_else(|| {
        refuse("it must start with s3:// (the S3 API; local disk is the default)")
    })?;
    let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
    let bucket_ok = (3..=63).contains(&bucket.len())
        && bucket
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'.');
    if !bucket_ok {
        return Err(refuse(
            "the bucket name is 3-63 lowercase letters, digits, '-' or '.'",
        ));
    }
    let prefix = prefix.trim_matches('/');
    if prefix.split('/').any(|p| p == "." || p == "..") {
        return Err(refuse("the prefix may not contain . or .. parts"));
    }
    Ok((bucket.to_string(), prefix.to_string()))
}

fn io_error(e: object_store::Error) -> io::Error {
    match e {
        object_store::Error::NotFound { .. } => io::Error::new(io::ErrorKind::NotFound, e),
        e => io::Error::other(e),
    }
}

impl ObjectBlobs {
    /// Connects to `url` (`s3://bucket/prefix`) with the environment's endpoint and
    /// credentials, and lists the prefix once so a wrong bucket, endpoint or key is an error
    /// at startup rather than at the first upload.
    pub async fn connect(url: &str) -> Result<ObjectBlobs, ObjectStoreError> {
        let (bucket, prefix) = parse_url(url)?;
        let mut builder = AmazonS3Builder::from_env().with_bucket_name(&bucket);
        let region = std::env::var("AWS_REGION")
            .or_else(|_| std::env::var("AWS_DEFAULT_REGION"))
            .unwrap_or_else(|_| "us-east-1".to_string());
        builder = builder.with_region(region);
        if let Ok(endpoint) = std::env::var("AWS_ENDPOINT_URL") {
            builder = builder
                .with_allow_http(endpoint.starts_with("http://"))
                .with_endpoint(endpoint);
        }
        let store: Arc<dyn ObjectStore> =
            Arc::new(builder.build().map_err(|e| ObjectStoreError::Url {
                url: url.to_string(),
                reason: e.to_string(),
            })?);
        let blobs = ObjectBlobs {
            store,
            prefix,
            url: url.to_string(),
        };
        let listed = tokio::time::timeout(
            CONNECT_TIMEOUT,
            blobs.store.list_with_delimiter(Some(&blobs.key(""))),
        )
        .await;
        let reason = match listed {
            Ok(Ok(_)) => return Ok(blobs),
            Ok(Err(e)) => e.to_string(),
            Err(_) => format!("no answer within {} s", CONNECT_TIMEOUT.as_secs()),
        };
        Err(ObjectStoreError::Unreachable {
            url: url.to_string(),
            reason,
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// `name` under the prefix.
    fn key(&self, name: &str) -> ObjectPath {
        match (self.prefix.is_empty(), name.is_empty()) {
            (true, _) => ObjectPath::from(name),
            (false, true) => ObjectPath::from(self.prefix.as_str()),
            (false, false) => ObjectPath::from(format!("{}/{name}", self.prefix)),
        }
    }

    /// Streams `body` into a multipart upload under `tmp/`, hashing it; aborts the upload
    /// when the body fails or passes `limit`.
    pub(super) async fn receive(&self, body: Body, limit: u64) -> Result<Received, ReceiveError> {
        let path = self.key(&format!("tmp/{}", uuid::Uuid::now_v7()));
        let upload = self.store.put_multipart(&path).await.map_err(io_error)?;
        let mut writer = WriteMultipart::new(upload);
        let mut hasher = Sha256::new();
        let mut size = 0u64;
        let mut stream = body.into_data_stream();
        let failure = loop {
            let chunk = match stream.next().await {
                None => break None,
                Some(Err(e)) => break Some(ReceiveError::Body(e)),
                Some(Ok(chunk)) => chunk,
            };
            size += chunk.len() as u64;
            if size > limit {
                break Some(ReceiveError::TooLarge(limit));
            }
            hasher.update(&chunk);
            if let Err(e) = writer.wait_for_capacity(PARTS_IN_FLIGHT).await {
                break Some(ReceiveError::Io(io_error(e)));
            }
            writer.write(&chunk);
        };
        if let Some(e) = failure {
            if let Err(abort) = writer.abort().await {
                tracing::warn!(path = %path, error = %abort, "could not abort a cut-off upload");
            }
            return Err(e);
        }
        writer.finish().await.map_err(io_error)?;
        Ok(Received {
            staged: Some(Staged::Object(StagedObject {
                store: self.store.clone(),
                path,
            })),
            sha256: hex::encode(hasher.finalize()),
            size,
        })
    }

    /// Copies a staged upload to `name` (unless a blob is there already) and deletes it.
    pub(super) async fn publish(&self, staged: StagedObject, name: &str) -> io::Result<()> {
        let target = self.key(name);
        match self.store.head(&target).await {
            Ok(_) => {}
            Err(object_store::Error::NotFound { .. }) => {
                if let Err(e) = self.store.copy(&staged.path, &target).await {
                    staged.discard();
                    return Err(io_error(e));
                }
            }
            Err(e) => {
                staged.discard();
                return Err(io_error(e));
            }
        }
        self.store.delete(&staged.path).await.map_err(io_error)
    }

    /// The blob `name`'s length and bytes.
    pub(super) async fn read(
        &self,
        name: &str,
    ) -> io::Result<(u64, BoxStream<'static, io::Result<Bytes>>)> {
        let got = self.store.get(&self.key(name)).await.map_err(io_error)?;
        let len = got.meta.size;
        let stream = got.into_stream().map(|r| r.map_err(io_error)).boxed();
        Ok((len, stream))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_name_a_bucket_and_a_prefix() {
        assert_eq!(
            parse_url("s3://icod-lab/checkpoints/").unwrap(),
            ("icod-lab".to_string(), "checkpoints".to_string())
        );
        assert_eq!(
            parse_url("s3://icod-lab").unwrap(),
            ("icod-lab".to_string(), String::new())
        );
        for (url, reason) in [
            ("/var/blobs", "must start with s3://"),
            ("gs://b/p", "must start with s3://"),
            ("s3://Big_Bucket/p", "bucket name"),
            ("s3://ok-bucket/a/../b", "may not contain"),
        ] {
            let e = parse_url(url).unwrap_err().to_string();
            assert!(e.contains(reason) && e.contains(url), "{url}: {e}");
        }
    }
}
