//! Content-addressed blob storage: a checkpoint's bytes live at `DATA_DIR/blobs/ab/cdef…`,
//! named by their sha256, so identical checkpoints are stored once and a name can never point
//! outside the blob directory (it is always 64 hex digits computed here, never a client string).
//!
//! Uploads stream into `DATA_DIR/tmp/` while being hashed; only a verified file is renamed into
//! place. Downloads are hashed again while they stream.

use std::io;
use std::path::{Path, PathBuf};

use axum::body::{Body, Bytes};
use futures_util::{Stream, StreamExt};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use tokio_util::io::ReaderStream;

#[derive(Debug)]
pub struct Blobs {
    blobs: PathBuf,
    tmp: PathBuf,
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

/// A fully received, hashed upload in the temp directory; removed on drop unless published.
#[derive(Debug)]
pub struct Received {
    temp: Option<PathBuf>,
    pub sha256: String,
    pub size: u64,
}

impl Drop for Received {
    fn drop(&mut self) {
        if let Some(path) = self.temp.take() {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// The state of a verifying download.
struct Verifying {
    inner: ReaderStream<tokio::fs::File>,
    hasher: Sha256,
    expected: String,
    held: Option<Bytes>,
    done: bool,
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

impl Blobs {
    /// Creates the directories and clears uploads left half-done by a previous run.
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
        Ok(Blobs { blobs, tmp })
    }

    /// Where the blob with this hash lives. `sha256` must satisfy [`is_sha256`].
    pub fn path(&self, sha256: &str) -> PathBuf {
        debug_assert!(is_sha256(sha256));
        self.blobs.join(&sha256[..2]).join(&sha256[2..])
    }

    /// Streams `body` into a temp file, hashing it, and stops at `limit` bytes.
    pub async fn receive(&self, body: Body, limit: u64) -> Result<Received, ReceiveError> {
        let path = self.tmp.join(format!("{}.part", uuid::Uuid::now_v7()));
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
            temp: Some(path),
            sha256: hex::encode(hasher.finalize()),
            size,
        })
    }

    /// Moves a verified upload to its content address (a no-op when that blob exists).
    pub fn publish(&self, received: &mut Received) -> io::Result<()> {
        let target = self.path(&received.sha256);
        if let Some(parent) = target.parent() {
            std::fs::create_dir_all(parent)?;
        }
        let temp = received
            .temp
            .as_ref()
            .ok_or_else(|| io::Error::other("upload already published"))?;
        if target.exists() {
            std::fs::remove_file(temp)?;
        } else {
            std::fs::rename(temp, &target)?;
        }
        received.temp = None;
        Ok(())
    }

    /// The blob's length and its bytes as a stream that hashes what it sends and ends with an
    /// error (the response is cut short) when the bytes on disk no longer match their name.
    pub async fn read_verified(
        &self,
        sha256: &str,
    ) -> io::Result<(u64, impl Stream<Item = io::Result<Bytes>> + Send + 'static)> {
        let file = tokio::fs::File::open(self.path(sha256)).await?;
        let len = file.metadata().await?.len();
        let state = Verifying {
            inner: ReaderStream::new(file),
            hasher: Sha256::new(),
            expected: sha256.to_string(),
            held: None,
            done: false,
        };
        // N.B. each chunk is held back until the next one is read, and the last one is sent
        // only after the hash checks out: once Content-Length bytes are out, the client would
        // take the body as complete and an error after them would go unseen.
        let stream = futures_util::stream::unfold(state, |mut st| async move {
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
                        tracing::error!(expected = %st.expected, %got, "blob on disk does not match its hash");
                        let e = io::Error::new(
                            io::ErrorKind::InvalidData,
                            format!("blob {} is corrupt on disk (hashes to {got})", st.expected),
                        );
                        return Some((Err(e), st));
                    }
                }
            }
        });
        Ok((len, stream))
    }
}
