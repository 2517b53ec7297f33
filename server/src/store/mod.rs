//! Every SQL statement of the server lives under this module; handlers call typed functions.
//!
//! # Transactions, locks, and timeouts
//!
//! SQLite has one writer at a time. Every transaction that writes starts with `BEGIN IMMEDIATE`
//! ([`Store::write`]), which takes the write lock up front: a deferred transaction that reads
//! first and writes later can fail with `SQLITE_BUSY` when another writer committed in between,
//! and the busy timeout does not help there. With the lock taken at `BEGIN`, concurrent writers
//! queue on the busy timeout instead, and a check made at the start of a transaction (is this
//! lease still current? is this stage still queued?) still holds when it commits.
//!
//! Reads use the same pool outside transactions; WAL lets them run beside the writer.
//!
//! # Fencing
//!
//! A lease is *current* when it is `active`, not past `expires_at`, and its stage is `running`
//! with `current_lease` pointing at it. [`fence::fence`] checks that inside the transaction that
//! stores a worker's report and returns a [`fence::CurrentLease`], whose methods are the only
//! statements that record points or checkpoints, extend, complete or fail a lease (the heartbeat
//! asks [`fence::standing`], which also tells a canceled stage apart). So a worker whose lease
//! expired (and whose stage may already run elsewhere as a new attempt) can never write a row.
//!
//! A lease is also bound to the worker it was granted to: every lease verb names the calling
//! worker (resolved from the key it got at registration), and a verb from any other worker is
//! refused with [`StoreError::NotHolder`] (403) before anything else is looked at. 403 rather
//! than 409: the lease is fine, the caller is not allowed to touch it, and its holder must not be
//! disturbed; a worker reads 409 as "my lease is gone, stop".

pub mod cache;
pub mod chain_state;
pub mod chains;
pub mod checkpoints;
pub mod dashboard;
pub mod fence;
pub mod leases;
pub mod metrics;
pub mod report;
pub mod stats;
pub mod tokens;
pub mod weights;
pub mod workers;

use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use axum::http::StatusCode;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Sqlite, SqlitePool, Transaction};
use tokio::sync::Notify;

use crate::events::{EventBody, EventBus};

/// The migrations in the workspace's `migrations/`, embedded in the binary.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// Whether the store can use the database at `url`: SQLite only (`sqlite://PATH`,
/// `sqlite::memory:`). sqlx's SQLite driver would take any other URL for a file name, so a
/// `postgres://…` URL used to become a new SQLite file named after it; this refuses it instead,
/// with a message naming the engines there are.
pub fn check_database_url(url: &str) -> Result<(), String> {
    if url
        .get(..7)
        .is_some_and(|s| s.eq_ignore_ascii_case("sqlite:"))
    {
        return Ok(());
    }
    let engine = match url.split_once("://") {
        Some((scheme, _)) => format!("`{scheme}://`"),
        None => format!("`{url}`"),
    };
    Err(format!(
        "{engine} is not a database this server can use: it supports SQLite \
         (sqlite://PATH, e.g. sqlite:///var/lib/icod/icod.sqlite)"
    ))
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("no {what} with id {id}")]
    NotFound { what: &'static str, id: String },
    /// The lease the caller reports on is not the stage's current one any more.
    #[error("lease {0} is no longer current (expired, ended, or its stage moved on)")]
    StaleLease(String),
    /// A lease verb from a worker other than the one the lease was granted to.
    #[error("lease {lease} belongs to another worker; nothing was stored")]
    NotHolder { lease: String },
    #[error("{0}")]
    Conflict(String),
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    #[error("migrations: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A stored value that does not decode (a row written by another version, or edited).
    #[error("corrupt row: {0}")]
    Corrupt(String),
}

impl StoreError {
    pub fn status(&self) -> StatusCode {
        match self {
            StoreError::NotFound { .. } => StatusCode::NOT_FOUND,
            StoreError::StaleLease(_) | StoreError::Conflict(_) => StatusCode::CONFLICT,
            StoreError::NotHolder { .. } => StatusCode::FORBIDDEN,
            StoreError::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            StoreError::Db(_) | StoreError::Migrate(_) | StoreError::Corrupt(_) => {
                StatusCode::INTERNAL_SERVER_ERROR
            }
        }
    }

    pub fn code(&self) -> &'static str {
        match self {
            StoreError::NotFound { .. } => "not_found",
            StoreError::StaleLease(_) => "stale_lease",
            StoreError::NotHolder { .. } => "not_lease_holder",
            StoreError::Conflict(_) => "conflict",
            StoreError::Invalid { .. } => "invalid",
            StoreError::Db(_) | StoreError::Migrate(_) | StoreError::Corrupt(_) => "internal",
        }
    }

    pub fn field(&self) -> Option<&str> {
        match self {
            StoreError::Invalid { field, .. } => Some(field),
            _ => None,
        }
    }

    pub(crate) fn not_found(what: &'static str, id: impl Into<String>) -> Self {
        StoreError::NotFound {
            what,
            id: id.into(),
        }
    }
}

pub type StoreResult<T> = Result<T, StoreError>;

pub(crate) use crate::clock::ms;
pub use crate::clock::now_ms;

/// A new time-ordered id.
pub(crate) fn new_id() -> String {
    uuid::Uuid::now_v7().to_string()
}

/// The pool, the bus its writes announce themselves on, and the lease waiters' wake-up.
#[derive(Debug, Clone)]
pub struct Store {
    pub pool: SqlitePool,
    pub events: Arc<EventBus>,
    /// Woken after every commit that may have made a stage ready (see [`Store::commit`]):
    /// long-polling workers look again at once.
    pub ready: Arc<Notify>,
}

impl Store {
    /// Opens (creating if missing) the database at `url` with WAL, a busy timeout and foreign
    /// keys on, and applies the migrations.
    pub async fn open(url: &str) -> StoreResult<Store> {
        check_database_url(url).map_err(|message| StoreError::Invalid {
            field: "database_url".into(),
            message,
        })?;
        let options = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // N.B. NORMAL is durable across process crashes in WAL mode; only a power loss can
            // drop the last transactions.
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true)
            // N.B. the sweeper checkpoints the WAL every second ([`Store::checkpoint_wal`]), off
            // the request path; left to SQLite, every ~1000 pages the commit that crossed the
            // line copied them back and synced the file itself (issue 19: 17 ms for 1-2 % of
            // submissions). This bound only matters if the sweeper falls behind.
            .pragma("wal_autocheckpoint", "16384");
        if let Some(parent) = options.get_filename().parent() {
            if !parent.as_os_str().is_empty() && !Path::new(parent).exists() {
                std::fs::create_dir_all(parent).map_err(|e| StoreError::Db(sqlx::Error::Io(e)))?;
            }
        }
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(30))
            .connect_with(options)
            .await?;
        MIGRATOR.run(&pool).await?;
        Ok(Store {
            pool,
            events: Arc::new(EventBus::default()),
            ready: Arc::new(Notify::new()),
        })
    }

    /// A write transaction holding SQLite's write lock from its first statement.
    /// Copies the write-ahead log back into the database without blocking readers or writers
    /// (`PRAGMA wal_checkpoint(PASSIVE)`): the sweeper's job every tick.
    pub async fn checkpoint_wal(&self) -> StoreResult<()> {
        sqlx::query("PRAGMA wal_checkpoint(PASSIVE)")
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn write(&self) -> StoreResult<Transaction<'static, Sqlite>> {
        Ok(self.pool.begin_with("BEGIN IMMEDIATE").await?)
    }

    /// Commits a write transaction and then announces what it changed (see [`crate::events`]);
    /// when that may have made a stage ready, wakes the lease waiters. The one place they are
    /// woken: every write that queues, requeues or finishes a stage, or lifts a pause, commits
    /// here.
    pub(crate) async fn commit(
        &self,
        tx: Transaction<'static, Sqlite>,
        events: Vec<EventBody>,
    ) -> StoreResult<()> {
        let wake = events.iter().any(EventBody::may_ready_a_stage);
        self.events.commit(tx, events).await?;
        if wake {
            self.ready.notify_waiters();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_sqlite_urls_are_databases_the_store_can_use() {
        for ok in [
            "sqlite:///var/lib/icod.sqlite",
            "SQLITE://x.db",
            "sqlite::memory:",
        ] {
            assert_eq!(check_database_url(ok), Ok(()), "{ok}");
        }
        let e = check_database_url("postgres://postgres@127.0.0.1:5432/postgres").unwrap_err();
        assert!(
            e.starts_with("`postgres://` is not") && e.contains("SQLite"),
            "{e}"
        );
        let e = check_database_url("icod.sqlite").unwrap_err();
        assert!(e.contains("sqlite://PATH"), "{e}");
    }

    #[tokio::test]
    async fn open_refuses_another_engine_before_touching_the_disk() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("postgres://{}/db", dir.path().display());
        let Err(e) = Store::open(&url).await else {
            panic!("{url} was opened");
        };
        assert!(matches!(e, StoreError::Invalid { ref field, .. } if field == "database_url"));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[tokio::test]
    async fn the_wal_is_checkpointed_by_the_store_not_by_whichever_commit_crosses_a_line() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("icod.sqlite").display());
        let store = Store::open(&url).await.unwrap();
        let every: i64 = sqlx::query_scalar("PRAGMA wal_autocheckpoint")
            .fetch_one(&store.pool)
            .await
            .unwrap();
        assert_eq!(every, 16384);
        store.create_token("t", tokens::Role::Reader).await.unwrap();
        store.checkpoint_wal().await.unwrap();
        // (busy, frames in the log, frames checkpointed): all of the log is in the database.
        let (busy, log, done): (i64, i64, i64) = sqlx::query_as("PRAGMA wal_checkpoint(PASSIVE)")
            .fetch_one(&store.pool)
            .await
            .unwrap();
        assert_eq!((busy, log), (0, done), "nothing left to copy");
        assert!(log > 0, "the writes went through the log");
    }
}
