//! The state every handler shares: cheap to clone (everything behind `Arc` or a pool).

use std::sync::Arc;

use tokio_util::sync::CancellationToken;

use crate::blobs::Blobs;
use crate::config::Config;
use crate::store::Store;

#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub config: Arc<Config>,
    pub blobs: Arc<Blobs>,
    /// Cancelled when the server shuts down, so long polls answer instead of holding it up.
    pub shutdown: CancellationToken,
}
