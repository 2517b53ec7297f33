//! The heartbeat of a lease (or an evaluation), and the flags through which it (and the
//! reporter) tell the runner to stop.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use crate::client::Client;

/// Set by the heartbeat task and the reporter; read by the runner through `should_stop`.
#[derive(Debug, Default)]
pub(crate) struct Flags {
    canceled: AtomicBool,
    lost: AtomicBool,
}

impl Flags {
    pub(crate) fn canceled(&self) -> bool {
        self.canceled.load(Ordering::Relaxed)
    }
    pub(crate) fn lost(&self) -> bool {
        self.lost.load(Ordering::Relaxed)
    }
    pub(crate) fn set_canceled(&self) {
        self.canceled.store(true, Ordering::Relaxed)
    }
    pub(crate) fn set_lost(&self) {
        self.lost.store(true, Ordering::Relaxed)
    }
}

/// From a grant's `heartbeat_ms`: how often to beat, and the lease period (three beats) after
/// which a worker whose beats do not get through stops. N.B. from the interval, not the
/// grant's `expires_at`: the server's clock need not agree with ours.
pub(crate) fn periods(heartbeat_ms: i64) -> (Duration, Duration) {
    let every = Duration::from_millis(u64::try_from(heartbeat_ms).unwrap_or(1000).max(100));
    let period = Duration::from_millis(
        u64::try_from(heartbeat_ms.saturating_mul(3))
            .unwrap_or(0)
            .max(1000),
    );
    (every, period)
}

/// Renews what the heartbeat path `path` names (a lease, or an evaluation) every `every`
/// until `done`; sets `flags` when the server cancels the stage, when the lease is gone, or
/// when no heartbeat got through for a whole lease period.
pub(crate) async fn heartbeat(
    client: Client,
    path: String,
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
            r = client.heartbeat_at(&path) => r,
            _ = done.cancelled() => return,
        };
        match beat {
            Ok(reply) if reply.cancel => {
                tracing::warn!(held = %path, "the server canceled the stage");
                flags.set_canceled();
                return;
            }
            Ok(_) => last_ok = Instant::now(),
            Err(e) if e.is_stale_lease() => {
                tracing::warn!(held = %path, error = %e, "lease lost");
                flags.set_lost();
                return;
            }
            Err(e) => {
                if last_ok.elapsed() >= lease_period {
                    tracing::error!(held = %path, error = %e,
                                    "no heartbeat got through for a whole lease period; stopping");
                    flags.set_lost();
                    return;
                }
                tracing::warn!(held = %path, error = %e, "heartbeat failed");
            }
        }
    }
}
