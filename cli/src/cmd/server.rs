//! `icod server` (the orchestrator) and `icod token` (its API tokens).
//!
//! `icod token` works on the server's database directly, not over HTTP: it is run on the
//! server's machine by whoever runs the server, and it works before any admin token exists
//! (or after the last one was lost). SQLite's WAL lets it run while the server does.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Subcommand};
use icod_server::store::tokens::Role;
use icod_server::store::Store;
use icod_server::{Application, Config};

/// Where the server keeps its state.
#[derive(Debug, Args)]
pub struct StoreArgs {
    /// Directory for the database (unless --database-url) and checkpoint blobs.
    #[arg(long, env = "ICOD_DATA_DIR", default_value = "icod-data")]
    data_dir: PathBuf,
    /// The database: SQLite (sqlite:///var/lib/icod/icod.sqlite; default DATA_DIR/icod.sqlite)
    /// or PostgreSQL (postgres://USER:PASSWORD@HOST:PORT/DATABASE; the database must exist).
    #[arg(long, env = "ICOD_DATABASE_URL", value_parser = database_url)]
    database_url: Option<String>,
}

/// `--database-url`: refused at parse time (exit 2) unless the store can use it.
pub(crate) fn database_url(url: &str) -> Result<String, String> {
    icod_server::store::check_database_url(url).map(|()| url.to_string())
}

impl StoreArgs {
    fn config(&self) -> Config {
        Config {
            data_dir: self.data_dir.clone(),
            database_url: self.database_url.clone(),
            ..Config::default()
        }
    }
}

#[derive(Debug, Args)]
pub struct ServerArgs {
    /// Address to listen on. Loopback by default; give e.g. 0.0.0.0:8080 to serve the LAN.
    #[arg(long, env = "ICOD_BIND", default_value = "127.0.0.1:8080")]
    bind: SocketAddr,
    #[command(flatten)]
    store: StoreArgs,
    /// A lease not renewed by a heartbeat for this long expires; its stage is queued again.
    #[arg(long, default_value_t = 30)]
    lease_seconds: u64,
    /// Failed attempts a stage may have before it fails for good (lost workers do not count).
    #[arg(long, default_value_t = 3)]
    max_attempts: u32,
    /// Backoff after a stage's first failure; it doubles with each further failure.
    #[arg(long, default_value_t = 10)]
    retry_backoff_seconds: u64,
    /// Largest checkpoint upload accepted, in MiB.
    #[arg(long, default_value_t = 8192)]
    max_checkpoint_mib: u64,
    /// Use this secret as an admin token instead of generating one at the first start.
    #[arg(long, env = "ICOD_ADMIN_TOKEN", hide_env_values = true)]
    admin_token: Option<String>,
    /// Let the dashboard (and the API's reads) be read without a token. Loopback addresses
    /// only; acting (cancel, retry) still needs an admin token, given at the login form.
    #[arg(long)]
    open_dashboard: bool,
    /// Keep checkpoint blobs in an S3-compatible bucket, s3://BUCKET/PREFIX, instead of
    /// DATA_DIR/blobs. Endpoint and credentials from the environment: AWS_ENDPOINT_URL,
    /// AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION.
    #[arg(long, env = "ICOD_BLOBS", value_parser = blobs_url)]
    blobs: Option<String>,
}

/// `--blobs`: refused at parse time (exit 2) unless it names a bucket.
fn blobs_url(url: &str) -> Result<String, String> {
    icod_server::blobs::object::parse_url(url)
        .map(|_| url.to_string())
        .map_err(|e| e.to_string())
}

pub fn run_server(args: ServerArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.lease_seconds >= 1,
        "--lease-seconds must be at least 1"
    );
    anyhow::ensure!(args.max_attempts >= 1, "--max-attempts must be at least 1");
    let config = Config {
        bind: args.bind,
        lease_duration: Duration::from_secs(args.lease_seconds),
        max_attempts: args.max_attempts,
        retry_backoff: Duration::from_secs(args.retry_backoff_seconds),
        max_checkpoint_bytes: args.max_checkpoint_mib.saturating_mul(1 << 20),
        admin_token: args.admin_token.clone(),
        open_dashboard: args.open_dashboard,
        blobs: args.blobs.clone(),
        ..args.store.config()
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let open = config.open_dashboard;
        let database = config
            .database_url
            .as_deref()
            .map(icod_server::store::redacted_url);
        let app = Application::build(config).await?;
        let mut data = app.data_dir().display().to_string();
        if let Some(database) = database {
            data.push_str(&format!(", database {database}"));
        }
        if let Some(blobs) = app.blobs_location() {
            data.push_str(&format!(", blobs in {blobs}"));
        }
        if let Some(token) = app.bootstrap_token() {
            eprintln!("first start: created an admin token; it is shown only this once:");
            println!("{token}");
        }
        eprintln!(
            "icod server listening on http://{} (data in {data}); dashboard at http://{}/{}",
            app.local_addr(),
            app.local_addr(),
            if open {
                " (open: no token needed to read)"
            } else {
                ""
            }
        );
        app.run_until(icod_server::shutdown_signal()).await?;
        anyhow::Ok(())
    })
}

#[derive(Debug, Subcommand)]
pub enum TokenCommand {
    /// Create a token and print its secret (shown only this once).
    Create {
        /// admin (tokens and chains), worker (runs stages) or reader (reads only).
        #[arg(long, value_parser = ["admin", "worker", "reader"])]
        role: String,
        /// What the token is for, e.g. the worker's host.
        #[arg(long)]
        name: String,
        #[command(flatten)]
        store: StoreArgs,
    },
    /// Revoke a token by its id (see `icod token list`).
    Revoke {
        id: String,
        #[command(flatten)]
        store: StoreArgs,
    },
    /// List tokens (ids, names, roles; never secrets).
    List {
        #[command(flatten)]
        store: StoreArgs,
    },
}

pub fn run_token(command: TokenCommand) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let open = |s: &StoreArgs| {
            let url = s.config().database_url();
            async move {
                Store::open(&url)
                    .await
                    .with_context(|| format!("opening {url}"))
            }
        };
        match command {
            TokenCommand::Create { role, name, store } => {
                let role = Role::parse(&role).context("unknown role")?;
                let token = open(&store).await?.create_token(&name, role).await?;
                eprintln!(
                    "created {} token {} ({})",
                    token.info.role, token.info.id, token.info.name
                );
                println!("{}", token.token);
            }
            TokenCommand::Revoke { id, store } => {
                let token = open(&store).await?.revoke_token(&id).await?;
                println!("revoked {} ({}, {})", token.id, token.role, token.name);
            }
            TokenCommand::List { store } => {
                for t in open(&store).await?.list_tokens().await? {
                    let state = if t.revoked_at.is_some() {
                        "revoked"
                    } else {
                        "live"
                    };
                    println!("{}\t{}\t{}\t{}", t.id, t.role, state, t.name);
                }
            }
        }
        anyhow::Ok(())
    })
}
