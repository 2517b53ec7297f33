//! The server's resolved configuration: every value filled in, so the rest of the crate never
//! handles an "unset" knob. The CLI builds it from flags and environment variables.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Clone)]
pub struct Config {
    /// Where to listen: loopback unless told otherwise, so a server is never exposed by accident.
    pub bind: SocketAddr,
    /// Root for blobs (`blobs/ab/cdef…`) and upload temp files (`tmp/`).
    pub data_dir: PathBuf,
    /// `sqlite://…`; `None` = `DATA_DIR/icod.sqlite`.
    pub database_url: Option<String>,
    /// A lease not renewed for this long expires and its stage is queued again.
    pub lease_duration: Duration,
    /// How often the sweeper looks for expired leases.
    pub sweep_interval: Duration,
    /// Longest long-poll a worker may ask for (`wait` is clamped to it).
    pub max_lease_wait: Duration,
    /// Failures (not lost workers) a stage may have before it is failed for good.
    pub max_attempts: u32,
    /// Backoff after the n-th failure: `retry_backoff * 2^(n-1)`, capped at `max_backoff`.
    pub retry_backoff: Duration,
    pub max_backoff: Duration,
    /// Limit for JSON request bodies (413 beyond).
    pub max_json_bytes: usize,
    /// Limit for one checkpoint upload (413 beyond).
    pub max_checkpoint_bytes: u64,
    /// When set, this secret is (also) a valid admin token, and no token is generated at first
    /// start. Read from `ICOD_ADMIN_TOKEN` by the CLI.
    pub admin_token: Option<String>,
    /// Reading (the dashboard and the API's GETs) needs no token. Only on a loopback address:
    /// [`crate::startup::Application::build`] refuses it elsewhere.
    pub open_dashboard: bool,
    /// `s3://bucket/prefix`: checkpoint blobs in that bucket (`crate::blobs::object`);
    /// `None` = `DATA_DIR/blobs`.
    pub blobs: Option<String>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            bind: SocketAddr::from(([127, 0, 0, 1], 8080)),
            data_dir: PathBuf::from("icod-data"),
            database_url: None,
            lease_duration: Duration::from_secs(30),
            sweep_interval: Duration::from_secs(1),
            max_lease_wait: Duration::from_secs(60),
            max_attempts: 3,
            retry_backoff: Duration::from_secs(10),
            max_backoff: Duration::from_secs(600),
            max_json_bytes: 1 << 20,
            max_checkpoint_bytes: 8 << 30,
            admin_token: None,
            open_dashboard: false,
            blobs: None,
        }
    }
}

impl Config {
    /// The database URL in force.
    pub fn database_url(&self) -> String {
        match &self.database_url {
            Some(url) => url.clone(),
            None => format!("sqlite://{}", self.data_dir.join("icod.sqlite").display()),
        }
    }

    /// Heartbeat period the server suggests to workers: a third of the lease, so two heartbeats
    /// can be lost before the lease expires.
    pub fn heartbeat_interval(&self) -> Duration {
        self.lease_duration / 3
    }
}
