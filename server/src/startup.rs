//! Building and running the server: open the store (migrations), make sure an admin can get
//! in, give live leases their grace period, bind, then serve until told to stop.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::blobs::Blobs;
use crate::config::Config;
use crate::relay::Relay;
use crate::routes::app;
use crate::state::AppState;
use crate::store::{Store, StoreError};

#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("data directory {path}: {source}")]
    DataDir {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("binding {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("serving: {0}")]
    Serve(std::io::Error),
    #[error("--open-dashboard lets anyone read without a token, so it is for loopback addresses only, not {0}")]
    OpenDashboardNotLoopback(SocketAddr),
    #[error("--blobs: {0}")]
    Blobs(#[from] crate::blobs::object::ObjectStoreError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// A server bound to its socket, not yet serving. `build` then `run_until`; in between,
/// `local_addr` tells the port when binding to port 0.
pub struct Application {
    listener: TcpListener,
    state: AppState,
    bootstrap_token: Option<String>,
}

impl Application {
    pub async fn build(config: Config) -> Result<Application, StartError> {
        if config.open_dashboard && !config.bind.ip().is_loopback() {
            return Err(StartError::OpenDashboardNotLoopback(config.bind));
        }
        let data_err = |source| StartError::DataDir {
            path: config.data_dir.clone(),
            source,
        };
        std::fs::create_dir_all(&config.data_dir).map_err(data_err)?;
        let blobs = match &config.blobs {
            None => Blobs::open(&config.data_dir).map_err(data_err)?,
            Some(url) => Blobs::open_object_store(url).await?,
        };
        tracing::info!(blobs = %blobs.location(), "blob store open");
        let store = Store::open(&config.database_url()).await?;
        let bootstrap_token = store.bootstrap_admin(config.admin_token.as_deref()).await?;
        let graced = store.grant_grace(config.lease_duration).await?;
        if graced > 0 {
            tracing::info!(
                leases = graced,
                seconds = config.lease_duration.as_secs_f64(),
                "live leases from before the restart get one grace period"
            );
        }
        let listener = TcpListener::bind(config.bind)
            .await
            .map_err(|source| StartError::Bind {
                addr: config.bind,
                source,
            })?;
        let shutdown = CancellationToken::new();
        if store.engine == crate::store::Engine::Postgres {
            // Listening before serving: every event committed from here on reaches this
            // server's subscribers, whichever server commits it.
            let relay = Relay::connect(&config.database_url())
                .await
                .map_err(StoreError::from)?;
            tokio::spawn(relay.run(store.clone(), shutdown.clone()));
        }
        let state = AppState {
            store,
            config: Arc::new(config),
            blobs: Arc::new(blobs),
            shutdown,
        };
        Ok(Application {
            listener,
            state,
            bootstrap_token,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound TCP listener has an address")
    }

    /// The server's store: what a process embedding the server (the benches) writes through,
    /// so that its writes take turns with the server's own (`store::WriteTx`) instead of
    /// contending for SQLite's lock from a second pool.
    pub fn store(&self) -> Store {
        self.state.store.clone()
    }

    pub fn data_dir(&self) -> &std::path::Path {
        &self.state.config.data_dir
    }

    /// Where checkpoint blobs live when not under the data directory (`--blobs`).
    pub fn blobs_location(&self) -> Option<String> {
        self.state
            .config
            .blobs
            .is_some()
            .then(|| self.state.blobs.location())
    }

    /// The admin secret created at this start, when the database had no token at all; shown
    /// once, never stored in the clear.
    pub fn bootstrap_token(&self) -> Option<&str> {
        self.bootstrap_token.as_deref()
    }

    /// Serves until `shutdown` resolves, then stops accepting, lets in-flight requests finish
    /// (long polls answer at once), stops the sweeper and closes the database.
    pub async fn run_until(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), StartError> {
        let state = self.state;
        tracing::info!(addr = %self.listener.local_addr().map_err(StartError::Serve)?, "serving");
        let sweeper = tokio::spawn(crate::sweeper::run(state.clone()));
        let token = state.shutdown.clone();
        let served = axum::serve(self.listener, app(state.clone()))
            .with_graceful_shutdown(async move {
                shutdown.await;
                tracing::info!("shutting down");
                token.cancel();
            })
            .await;
        state.shutdown.cancel();
        if let Err(e) = sweeper.await {
            tracing::error!(error = %e, "sweeper task ended abnormally");
        }
        state.store.pool.close().await;
        served.map_err(StartError::Serve)
    }
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
}
