//! The state every handler shares: cheap to clone (everything behind `Arc` or a pool).

use std::sync::Arc;

use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;

use crate::blobs::Blobs;
use crate::config::Config;
use crate::store::Store;

#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub config: Arc<Config>,
    pub blobs: Arc<Blobs>,
    /// Woken whenever a stage may have become ready (chain submitted, stage finished, lease
    /// expired, chain resumed or retried): long-polling workers try again at once.
    pub ready: Arc<Notify>,
    /// Cancelled when the server shuts down, so long polls answer instead of holding it up.
    pub shutdown: CancellationToken,
}
