//! Wake-ups across servers on one PostgreSQL database: a commit that may make a stage ready
//! sends `NOTIFY` on [`READY_CHANNEL`] ([`crate::store::Store::commit`]), and every server
//! relays what it hears to its own long-polling workers. Without it a worker polling one server
//! would learn of a stage readied through another only at its next periodic look (a second
//! later). SQLite has one server, whose commits wake its waiters directly.

use std::convert::Infallible;
use std::time::Duration;

use sqlx::postgres::PgListener;
use tokio_util::sync::CancellationToken;

use crate::store::Store;

/// The PostgreSQL notification channel of "a stage may be ready".
pub const READY_CHANNEL: &str = "icod_ready";

/// Listens on [`READY_CHANNEL`] of the database at `url` and wakes `store`'s lease waiters at
/// each notification, until `shutdown`. A lost connection is opened again (a wake-up missed
/// meanwhile costs a waiter at most its periodic look).
pub async fn relay(store: Store, url: String, shutdown: CancellationToken) {
    loop {
        tokio::select! {
            Err(e) = listen(&store, &url) => {
                tracing::warn!(error = %e, "wake-ups from other servers stopped; retrying");
            }
            _ = shutdown.cancelled() => return,
        }
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs(1)) => {}
            _ = shutdown.cancelled() => return,
        }
    }
}

/// Relays notifications until the connection fails.
async fn listen(store: &Store, url: &str) -> Result<Infallible, sqlx::Error> {
    let mut listener = PgListener::connect(url).await?;
    listener.listen(READY_CHANNEL).await?;
    tracing::info!(channel = READY_CHANNEL, "relaying other servers' wake-ups");
    loop {
        listener.recv().await?;
        store.ready.notify_waiters();
    }
}
