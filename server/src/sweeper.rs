//! The background task that expires leases (and evaluations) whose workers stopped heartbeating, and moves the
//! database's write-ahead log back into it off the request path.

use crate::state::AppState;

/// Runs until `state.shutdown` is cancelled. A failed sweep is logged and tried again on the
/// next tick: the lease rows stay as they are, so nothing is lost by waiting.
pub async fn run(state: AppState) {
    let mut tick = tokio::time::interval(state.config.sweep_interval);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = state.shutdown.cancelled() => return,
        }
        // N.B. the store wakes the lease waiters when the sweep requeues a stage.
        if let Err(e) = state.store.expire_leases().await {
            tracing::error!(error = %e, "lease sweep failed");
        }
        if let Err(e) = state.store.expire_evaluations().await {
            tracing::error!(error = %e, "evaluation sweep failed");
        }
        if let Err(e) = state.store.checkpoint_wal().await {
            tracing::warn!(error = %e, "WAL checkpoint failed; SQLite's own will run");
        }
    }
}
