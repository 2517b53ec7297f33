//! Content-addressed blob storage: a checkpoint's bytes are named by their sha256, so identical
//! checkpoints are stored once and a name can never point outside the store (it is always 64
//! hex digits computed here, never a client string).
//!
//! Two backends behind one API:
//! - **disk** (the default): `DATA_DIR/blobs/ab/cdef…`. Uploads stream into `DATA_DIR/tmp/`
//!   while being hashed; only a verified file is renamed into place.
//! - **object storage** (`--blobs s3://bucket/prefix`, [`object`]): `prefix/ab/cdef…` in an
//!   S3-compatible bucket. Uploads stream into a multipart upload under `prefix/tmp/` while
//!   being hashed; only a verified upload is copied to its content address.
//!
//! Either way a cut-off or mismatching upload publishes nothing, and downloads are hashed again
//! while they stream.

pub mod object;

use std::io;
use std::path::{Path, PathBuf};

use axum::body::{Body, Bytes};
use futures_util::stream::BoxStream;
use futures_util::{Stream, StreamExt};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use tokio_util::io::ReaderStream;

use object::ObjectBlobs;

#[derive(Debug)]
pub struct Blobs {
    backend: Backend,
}

#[derive(Debug)]
enum Backend {
    Disk { blobs: PathBuf, tmp: PathBuf },
    Object(ObjectBlobs),
}

#[derive(Debug, thiserror::Error)]
pub enum ReceiveError {
    #[error("body larger than the limit of {0} bytes")]
    TooLarge(u64),
    #[error("reading the request body: {0}")]
    Body(axum::Error),
    #[error(transparent)]
    Io(#[from] io::Error),
}

/// A fully received, hashed upload, not yet at its content address; removed on drop unless
/// published.
#[derive(Debug)]
pub struct Received {
    staged: Option<Staged>,
    pub sha256: String,
    pub size: u64,
}

/// Where a received upload waits for [`Blobs::publish`].
#[derive(Debug)]
enum Staged {
    File(PathBuf),
    Object(object::StagedObject),
}

impl Drop for Received {
    fn drop(&mut self) {
        match self.staged.take() {
            Some(Staged::File(path)) => {
                let _ = std::fs::remove_file(path);
            }
            Some(Staged::Object(staged)) => staged.discard(),
            None => {}
        }
    }
}

/// Removes a partial upload if receiving stops half-way (error or client gone).
struct TempGuard(Option<PathBuf>);

impl Drop for TempGuard {
    fn drop(&mut self) {
        if let Some(path) = self.0.take() {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// Whether `s` is a sha256 as this module writes them: 64 lowercase hex digits.
pub fn is_sha256(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// The blob's name under its store's root: `ab/cdef…` (two levels keep directories small).
fn blob_name(sha256: &str) -> String {
    debug_assert!(is_sha256(sha256));
    format!("{}/{}", &sha256[..2], &sha256[2..])
}

impl Blobs {
    /// Blobs on local disk under `data_dir`: creates the directories and clears uploads left
    /// half-done by a previous run.
    pub fn open(data_dir: &Path) -> io::Result<Blobs> {
        let blobs = data_dir.join("blobs");
        let tmp = data_dir.join("tmp");
        std::fs::create_dir_all(&blobs)?;
        std::fs::create_dir_all(&tmp)?;
        for entry in std::fs::read_dir(&tmp)? {
            let path = entry?.path();
            if path.extension().is_some_and(|e| e == "part") {
                std::fs::remove_file(&path)?;
            }
        }
        Ok(Blobs {
            backend: Backend::Disk { blobs, tmp },
        })
    }

    /// Blobs in an S3-compatible bucket ([`object::ObjectBlobs::connect`]).
    pub async fn open_object_store(url: &str) -> Result<Blobs, object::ObjectStoreError> {
        Ok(Blobs {
            backend: Backend::Object(ObjectBlobs::connect(url).await?),
        })
    }

    /// Where blobs live, for the startup log.
    pub fn location(&self) -> String {
        match &self.backend {
            Backend::Disk { blobs, .. } => blobs.display().to_string(),
            Backend::Object(o) => o.url().to_string(),
        }
    }

    /// Streams `body` into the backend's staging area, hashing it, and stops at `limit` bytes.
    pub async fn receive(&self, body: Body, limit: u64) -> Result<Received, ReceiveError> {
        let tmp = match &self.backend {
            Backend::Disk { tmp, .. } => tmp,
            Backend::Object(o) => return o.receive(body, limit).await,
        };
        let path = tmp.join(format!("{}.part", uuid::Uuid::now_v7()));
        let mut guard = TempGuard(Some(path.clone()));
        let mut file = tokio::fs::File::create(&path).await?;
        let mut hasher = Sha256::new();
        let mut size = 0u64;
        let mut stream = body.into_data_stream();
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(ReceiveError::Body)?;
            size += chunk.len() as u64;
            if size > limit {
                return Err(ReceiveError::TooLarge(limit));
            }
            hasher.update(&chunk);
            file.write_all(&chunk).await?;
        }
        file.sync_all().await?;
        drop(file);
        guard.0 = None;
        Ok(Received {
            staged: Some(Staged::File(path)),
            sha256: hex::encode(hasher.finalize()),
            size,
        })
    }

    /// Moves a verified upload to its content address (a no-op when that blob exists).
    pub async fn publish(&self, received: &mut Received) -> io::Result<()> {
        let staged = received
            .staged
            .take()
            .ok_or_else(|| io::Error::other("upload already published"))?;
        let name = blob_name(&received.sha256);
        match (&self.backend, staged) {
            (Backend::Disk { blobs, .. }, Staged::File(temp)) => {
                let target = blobs.join(&name);
                let placed = (|| {
                    if let Some(parent) = target.parent() {
                        std::fs::create_dir_all(parent)?;
                    }
                    if target.exists() {
                        std::fs::remove_file(&temp)
                    } else {
                        std::fs::rename(&temp, &target)
                    }
                })();
                if placed.is_err() {
                    received.staged = Some(Staged::File(temp));
                }
                placed
            }
            (Backend::Object(o), Staged::Object(staged)) => o.publish(staged, &name).await,
            (_, staged) => {
                received.staged = Some(staged);
                Err(io::Error::other("upload staged in another blob store"))
            }
        }
    }

    /// The blob's length and its bytes as a stream that hashes what it sends and ends with an
    /// error (the response is cut short) when the stored bytes no longer match their name.
    pub async fn read_verified(
        &self,
        sha256: &str,
    ) -> io::Result<(u64, impl Stream<Item = io::Result<Bytes>> + Send + 'static)> {
        let name = blob_name(sha256);
        let (len, inner): (u64, BoxStream<'static, io::Result<Bytes>>) = match &self.backend {
            Backend::Disk { blobs, .. } => {
                let file = tokio::fs::File::open(blobs.join(&name)).await?;
                let len = file.metadata().await?.len();
                (len, ReaderStream::new(file).boxed())
            }
            Backend::Object(o) => o.read(&name).await?,
        };
        Ok((len, verifying(inner, sha256.to_string())))
    }
}

/// The state of a verifying download.
struct Verifying {
    inner: BoxStream<'static, io::Result<Bytes>>,
    hasher: Sha256,
    expected: String,
    held: Option<Bytes>,
    done: bool,
}

/// `inner`, hashed on the way, ending with an error instead of its last chunk when the bytes
/// do not hash to `expected`.
fn verifying(
    inner: BoxStream<'static, io::Result<Bytes>>,
    expected: String,
) -> impl Stream<Item = io::Result<Bytes>> + Send + 'static {
    let state = Verifying {
        inner,
        hasher: Sha256::new(),
        expected,
        held: None,
        done: false,
    };
    // N.B. each chunk is held back until the next one is read, and the last one is sent
    // only after the hash checks out: once Content-Length bytes are out, the client would
    // take the body as complete and an error after them would go unseen.
    futures_util::stream::unfold(state, |mut st| async move {
        if st.done {
            return None;
        }
        loop {
            match st.inner.next().await {
                Some(Ok(chunk)) => {
                    st.hasher.update(&chunk);
                    if let Some(previous) = st.held.replace(chunk) {
                        return Some((Ok(previous), st));
                    }
                }
                Some(Err(e)) => {
                    st.done = true;
                    return Some((Err(e), st));
                }
                None => {
                    st.done = true;
                    let got = hex::encode(st.hasher.finalize_reset());
                    if got == st.expected {
                        return st.held.take().map(|last| (Ok(last), st));
                    }
                    tracing::error!(expected = %st.expected, %got, "stored blob does not match its hash");
                    let e = io::Error::new(
                        io::ErrorKind::InvalidData,
                        format!(
                            "blob {} is corrupt in storage (hashes to {got})",
                            st.expected
                        ),
                    );
                    return Some((Err(e), st));
                }
            }
        }
    })
}
