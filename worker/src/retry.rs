//! Retrying the server's transient failures with doubling backoff.

use std::future::Future;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use crate::client::ClientResult;

pub(crate) const MAX_BACKOFF: Duration = Duration::from_secs(10);

/// Calls `f` until it succeeds, fails for good, `deadline` passes, or (when `shutdown` is
/// given) the worker is shutting down. Only transient errors are retried, with doubling
/// backoff.
pub(crate) async fn retry<T, F, Fut>(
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
