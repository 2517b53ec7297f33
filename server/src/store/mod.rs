//! Every SQL statement of the server lives under this module; handlers call typed functions.
//!
//! # Two engines, one set of statements
//!
//! The store runs on SQLite (the embedded default) or PostgreSQL (a lab's shared database),
//! picked by the URL's scheme ([`Engine::of_url`]). Both go through sqlx's `Any` driver, so
//! every statement is written once: parameters as `$1`, `$2`… (which sqlx's SQLite driver
//! reads too), portable SQL, and the few places the dialects differ spelled by [`Engine`]
//! (`json_each` against `jsonb_array_elements_text`, positional parameters, the write lock).
//! Each engine has its own migrations (`migrations/sqlite`, `migrations/postgres`) building
//! the same tables, with integers as 64-bit, flags as 0/1 integers and JSON as text on both.
//!
//! # Transactions, locks, and timeouts
//!
//! Every transaction that writes holds the database's one write lock from its first statement
//! ([`Store::write`]): on SQLite `BEGIN IMMEDIATE`, on PostgreSQL a transaction-scoped advisory
//! lock ([`WRITE_LOCK`]) that every server process on the database takes. So writers are
//! serial on both engines, across server processes too, and a check made at the start of a
//! transaction (is this lease still current? is this stage still queued?) still holds when it
//! commits: the store's reasoning is the same whichever engine it runs on. On SQLite, a
//! deferred transaction that reads first and writes later could fail with `SQLITE_BUSY` when
//! another writer committed in between, and the busy timeout does not help there; with the
//! lock taken at `BEGIN`, concurrent writers queue on it instead.
//!
//! One exception, on PostgreSQL only: a lease's metric batches
//! ([`Store::write_lease_records`]) take no write lock, only row locks on their lease, stage
//! and chain; no other writer reads points to decide anything, and every writer that changes
//! whether the lease is current updates one of those rows, so the fence still holds.
//!
//! Reads use the same pool outside transactions; WAL (SQLite) and MVCC (PostgreSQL) let them
//! run beside the writer.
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
pub mod evaluations;
pub mod fence;
pub mod leases;
pub mod metrics;
pub mod packs;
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
use sqlx::any::{AnyConnectOptions, AnyPoolOptions};
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{Any, AnyPool, Connection, Executor, Transaction};
use tokio::sync::Notify;

use crate::events::{EventBody, EventBus};

/// SQLite's migrations (`migrations/sqlite`), embedded in the binary.
pub static SQLITE_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/sqlite");
/// PostgreSQL's migrations (`migrations/postgres`): the same tables in its dialect.
pub static POSTGRES_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/postgres");

/// The key of the PostgreSQL advisory lock every write transaction holds (see the module docs):
/// "icod" in ASCII, so that another application's locks on a shared database do not collide.
pub const WRITE_LOCK: i64 = 0x6963_6f64;

/// The database engines the store runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    Sqlite,
    Postgres,
}

impl Engine {
    /// The engine of a database URL: `sqlite://PATH` or `sqlite::memory:` for SQLite,
    /// `postgres://…` or `postgresql://…` for PostgreSQL. sqlx's SQLite driver would take any
    /// other URL for a file name, so a URL of another engine used to become a new SQLite file
    /// named after it; this refuses it instead, with a message naming the engines there are.
    pub fn of_url(url: &str) -> Result<Engine, String> {
        let scheme = |prefix: &str| {
            url.get(..prefix.len())
                .is_some_and(|s| s.eq_ignore_ascii_case(prefix))
        };
        if scheme("sqlite:") {
            return Ok(Engine::Sqlite);
        }
        if scheme("postgres://") || scheme("postgresql://") {
            return Ok(Engine::Postgres);
        }
        let engine = match url.split_once("://") {
            Some((scheme, _)) => format!("`{scheme}://`"),
            None => format!("`{url}`"),
        };
        Err(format!(
            "{engine} is not a database this server can use: it supports SQLite \
             (sqlite://PATH, e.g. sqlite:///var/lib/icod/icod.sqlite) and PostgreSQL \
             (postgres://USER:PASSWORD@HOST:PORT/DATABASE)"
        ))
    }

    /// The engine behind a connection of the store's pool.
    pub(crate) fn of(conn: &sqlx::AnyConnection) -> Engine {
        if conn.backend_name().eq_ignore_ascii_case("postgresql") {
            Engine::Postgres
        } else {
            Engine::Sqlite
        }
    }

    /// SQL: the values of the JSON array of strings bound as `param`, as a one-column
    /// subquery (`x IN ({})`).
    pub(crate) fn json_strings(self, param: &str) -> String {
        match self {
            Engine::Sqlite => format!("SELECT value FROM json_each({param})"),
            Engine::Postgres => format!("SELECT jsonb_array_elements_text(CAST({param} AS jsonb))"),
        }
    }

    /// SQL: the row locks of the lease fence ([`fence::standing`], over leases `l`, stages `s`
    /// and chains `c`), which let a lease's records be written beside the other writers on
    /// PostgreSQL ([`Store::write_lease_records`]); nothing on SQLite, whose writers are all
    /// serial.
    pub(crate) fn fence_locks(self) -> &'static str {
        match self {
            Engine::Sqlite => "",
            Engine::Postgres => " FOR NO KEY UPDATE OF l FOR SHARE OF s, c",
        }
    }

    /// SQL, after a `SELECT`'s `LIMIT`: on PostgreSQL, lock the row of `table` it picks and
    /// skip rows another transaction holds (a claim); nothing on SQLite, whose writers are
    /// serial.
    pub(crate) fn skip_locked(self, table: &str) -> String {
        match self {
            Engine::Sqlite => String::new(),
            Engine::Postgres => format!(" FOR UPDATE OF {table} SKIP LOCKED"),
        }
    }

    /// SQL: the `n`-th (from 1) parameter of a statement whose parameters are bound in the
    /// order they appear. `?` on SQLite: sqlx's SQLite driver looks each numbered parameter
    /// up by name, a scan of the statement's names, so 1,500 of them in one statement spent a
    /// third of ingestion there (issue 19, perf); `$n` on PostgreSQL.
    pub(crate) fn positional(self, n: usize) -> String {
        match self {
            Engine::Sqlite => "?".to_string(),
            Engine::Postgres => format!("${n}"),
        }
    }

    /// SQL: the rows of a multi-row `VALUES`, `rows` of `columns` parameters each, numbered
    /// from `first` in the order they are bound.
    pub(crate) fn value_rows(self, first: usize, rows: usize, columns: usize) -> String {
        (0..rows)
            .map(|r| {
                let row: Vec<String> = (0..columns)
                    .map(|c| self.positional(first + r * columns + c))
                    .collect();
                format!("({})", row.join(", "))
            })
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// SQL: whether the JSON array at `field` of the JSON text `column` holds the string bound
    /// as `param`.
    pub(crate) fn json_array_has(self, column: &str, field: &str, param: &str) -> String {
        match self {
            Engine::Sqlite => format!(
                "EXISTS (SELECT 1 FROM json_each({column}, '$.{field}') t WHERE t.value = {param})"
            ),
            Engine::Postgres => format!(
                "EXISTS (SELECT 1 FROM jsonb_array_elements_text(
                     CAST({column} AS jsonb) -> '{field}') t(value) WHERE t.value = {param})"
            ),
        }
    }
}

/// `url` without its password, to show people (`postgres://icod:SECRET@db/icod` →
/// `postgres://icod@db/icod`).
pub fn redacted_url(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    match rest.split_once('@') {
        Some((user, host)) if !user.contains('/') => {
            let user = user.split_once(':').map_or(user, |(name, _)| name);
            format!("{scheme}://{user}@{host}")
        }
        _ => url.to_string(),
    }
}

/// Whether the store can use the database at `url` (see [`Engine::of_url`]).
pub fn check_database_url(url: &str) -> Result<(), String> {
    Engine::of_url(url).map(|_| ())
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
    pub pool: AnyPool,
    pub engine: Engine,
    pub events: Arc<EventBus>,
    /// Woken after every commit that may have made a stage ready (see [`Store::commit`]), and
    /// on PostgreSQL after such a commit of another server on the database
    /// ([`crate::relay`]): long-polling workers look again at once.
    pub ready: Arc<Notify>,
    /// This process's writers' turns (see [`WriteTx`]).
    writers: Arc<tokio::sync::Mutex<()>>,
    /// Lease polls looking for a ready stage take turns (see [`Store::grant`]); the turn holds
    /// when the last look that found no stage began.
    pub(crate) lookers: Arc<tokio::sync::Mutex<Option<std::time::Instant>>>,
    /// PostgreSQL: the server processes of this pool's connections (see [`OwnBackends`]).
    own_backends: Arc<OwnBackends>,
}

/// The PostgreSQL backend process ids of a pool's connections, newest last, as each
/// connection reported its own (`pg_backend_pid()`) when it opened. A notification names the
/// backend that sent it, so [`crate::relay`] can tell this server's own commits, whose waiters
/// [`Store::commit`] woke already, and not wake them a second time while they grant.
///
/// N.B. ids of closed connections are not forgotten at once (sqlx says nothing when it closes
/// one); only the newest [`OwnBackends::KEPT`] are kept. Should another server's backend
/// reuse one of those ids, its wake-ups reach this server's waiters at their next periodic
/// look instead (a second); should a live connection's id fall out, its commits wake the
/// waiters twice, as before. Neither loses a stage.
#[derive(Debug, Default)]
pub(crate) struct OwnBackends(std::sync::Mutex<std::collections::VecDeque<u32>>);

impl OwnBackends {
    /// Four times the pool's size.
    const KEPT: usize = 4 * POSTGRES_CONNECTIONS as usize;

    fn record(&self, pid: u32) {
        let mut pids = self.0.lock().expect("backend ids");
        if pids.len() == Self::KEPT {
            pids.pop_front();
        }
        pids.push_back(pid);
    }

    fn contains(&self, pid: u32) -> bool {
        self.0.lock().expect("backend ids").contains(&pid)
    }
}

/// The PostgreSQL pool's size.
const POSTGRES_CONNECTIONS: u32 = 16;

impl Store {
    /// Opens the database at `url` and applies its engine's migrations. SQLite: creates the
    /// file if missing, with WAL, a busy timeout and foreign keys on. PostgreSQL: the database
    /// must exist; the tables are created in it.
    pub async fn open(url: &str) -> StoreResult<Store> {
        let engine = Engine::of_url(url).map_err(|message| StoreError::Invalid {
            field: "database_url".into(),
            message,
        })?;
        sqlx::any::install_default_drivers();
        let own_backends = Arc::new(OwnBackends::default());
        let pool = match engine {
            Engine::Sqlite => open_sqlite(url).await?,
            Engine::Postgres => open_postgres(url, own_backends.clone()).await?,
        };
        match engine {
            Engine::Sqlite => SQLITE_MIGRATOR.run(&pool).await?,
            Engine::Postgres => POSTGRES_MIGRATOR.run(&pool).await?,
        }
        Ok(Store {
            pool,
            engine,
            events: Arc::new(EventBus::default()),
            ready: Arc::new(Notify::new()),
            writers: Arc::new(tokio::sync::Mutex::new(())),
            lookers: Arc::new(tokio::sync::Mutex::new(None)),
            own_backends,
        })
    }

    /// Whether PostgreSQL backend `pid` is one of this store's connections (see
    /// [`OwnBackends`]).
    pub(crate) fn is_own_backend(&self, pid: u32) -> bool {
        self.own_backends.contains(pid)
    }

    /// Copies SQLite's write-ahead log back into the database without blocking readers or
    /// writers (`PRAGMA wal_checkpoint(PASSIVE)`): the sweeper's job every tick. PostgreSQL
    /// checkpoints by itself.
    pub async fn checkpoint_wal(&self) -> StoreResult<()> {
        if self.engine == Engine::Sqlite {
            sqlx::query("PRAGMA wal_checkpoint(PASSIVE)")
                .execute(&self.pool)
                .await?;
        }
        Ok(())
    }

    /// Refreshes PostgreSQL's planner statistics (`ANALYZE`), as its autovacuum does a little
    /// while after many rows arrive; a no-op on SQLite, whose plans do not depend on them. For
    /// the benches, which store in a minute what a lab stores in months: measured before
    /// autovacuum came round, a submit at 10,000 chains took 16.5 ms (p50) instead of 4.3.
    pub async fn refresh_statistics(&self) -> StoreResult<()> {
        if self.engine == Engine::Postgres {
            sqlx::query("ANALYZE").execute(&self.pool).await?;
        }
        Ok(())
    }

    /// A write transaction holding the database's write lock from its first statement (see
    /// the module docs), after this process's earlier writers ([`WriteTx`]).
    pub async fn write(&self) -> StoreResult<WriteTx> {
        let turn = self.turn().await;
        self.write_in(turn).await
    }

    /// This process's turn to write ([`WriteTx`]), before the transaction: what is read while
    /// holding it cannot be changed by this process's other writers meanwhile.
    pub(crate) async fn turn(&self) -> WriteTurn {
        WriteTurn(self.writers.clone().lock_owned().await)
    }

    /// [`Store::write`] in a turn already taken.
    pub(crate) async fn write_in(&self, turn: WriteTurn) -> StoreResult<WriteTx> {
        let tx = match self.engine {
            Engine::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await?,
            // N.B. `BEGIN` and the lock in one simple query: one round trip instead of two,
            // on every write (issue 19: grant latency is bound by round trips on PostgreSQL).
            Engine::Postgres => {
                self.pool
                    .begin_with(format!("BEGIN; SELECT pg_advisory_xact_lock({WRITE_LOCK})"))
                    .await?
            }
        };
        Ok(WriteTx {
            tx,
            _turn: Some(turn.0),
        })
    }

    /// A write transaction for what a lease's holder records on it alone (its metric
    /// batches), which no other writer reads to decide anything: on SQLite a [`Store::write`];
    /// on PostgreSQL without the write lock, so the batches of different leases are stored at
    /// once (issue 19: one backend stored every batch while the other core idled). The fence
    /// holds there by row locks instead: [`fence::standing`] locks the lease (exclusive), its
    /// stage and its chain (shared), and whatever ends, expires, replaces or cancels a lease
    /// updates one of those rows, so it waits for the batch to commit, or the batch waits for
    /// it and then reads the change.
    pub(crate) async fn write_lease_records(&self) -> StoreResult<WriteTx> {
        match self.engine {
            Engine::Sqlite => self.write().await,
            Engine::Postgres => Ok(WriteTx {
                tx: self.pool.begin().await?,
                _turn: None,
            }),
        }
    }

    /// Commits a write transaction and then announces what it changed (see [`crate::events`]);
    /// when that may have made a stage ready, wakes the lease waiters. The one place they are
    /// woken: every write that queues, requeues or finishes a stage, or lifts a pause, commits
    /// here, or through [`Store::commit_then`] when it knows better than its events whether it
    /// readied a stage (a grant readies none; a completion asks).
    pub(crate) async fn commit(&self, tx: WriteTx, events: Vec<EventBody>) -> StoreResult<()> {
        let wake = events.iter().any(EventBody::may_ready_a_stage);
        self.commit_then(tx, events, wake).await
    }

    /// Commits, announces `events`, and wakes the lease waiters when `wake`.
    async fn commit_then(
        &self,
        mut tx: WriteTx,
        events: Vec<EventBody>,
        wake: bool,
    ) -> StoreResult<()> {
        if self.engine == Engine::Postgres && !events.is_empty() {
            // N.B. delivered when the transaction commits, in commit order, to every server on
            // the database, this one too (`crate::relay`): each publishes them to its own
            // subscribers and wakes its own waiters, except for its own commits (below).
            for payload in crate::relay::payloads(&events) {
                sqlx::query("SELECT pg_notify($1, $2)")
                    .bind(crate::relay::EVENTS_CHANNEL)
                    .bind(payload)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
        } else {
            self.events.commit(tx, events).await?;
        }
        // The waiters of this server look at once, without waiting for the relay.
        if wake {
            self.ready.notify_waiters();
        }
        Ok(())
    }
}

/// A write transaction of [`Store::write`], and this process's turn to write, which it keeps
/// until it commits or is dropped (rolled back). Derefs to its connection.
///
/// N.B. writers of one process take turns in the order they asked (a FIFO mutex) before they
/// ask the database: SQLite's busy handler is no queue, but a sleep of 1 to 100 ms between
/// retries, so under contention (50 workers woken by one ready stage, a seeding loop) a writer
/// could sleep through many others' commits, or starve until its busy timeout ran out
/// ("database is locked" from the sweeper, issue 19), and grants waited for the sleep, not for
/// the lock. Only other processes (another server on a shared PostgreSQL, `icod token create`
/// on the file) meet at the database's lock.
pub struct WriteTx {
    tx: Transaction<'static, Any>,
    /// None only for [`Store::write_lease_records`] on PostgreSQL.
    _turn: Option<tokio::sync::OwnedMutexGuard<()>>,
}

/// A writer's place at the head of this process's queue of writers (see [`WriteTx`]).
pub(crate) struct WriteTurn(tokio::sync::OwnedMutexGuard<()>);

impl WriteTx {
    pub async fn commit(self) -> Result<(), sqlx::Error> {
        self.tx.commit().await
    }
}

impl std::ops::Deref for WriteTx {
    type Target = sqlx::AnyConnection;

    fn deref(&self) -> &Self::Target {
        &self.tx
    }
}

impl std::ops::DerefMut for WriteTx {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.tx
    }
}

/// A connection idle at least this long is checked before it is handed out.
pub const IDLE_BEFORE_PING: Duration = Duration::from_secs(1);

/// What both engines' pools share. A connection is pinged before use only after it sat idle
/// for [`IDLE_BEFORE_PING`] (a database restarted meanwhile is found then, and the connection
/// replaced): sqlx pings on every acquire by default, and on PostgreSQL each ping is a round
/// trip, four on the way from a submit to its grant (issue 19: grant latency).
fn pool_options() -> AnyPoolOptions {
    AnyPoolOptions::new()
        .acquire_timeout(Duration::from_secs(30))
        .test_before_acquire(false)
        .before_acquire(|conn, meta| {
            Box::pin(async move {
                if meta.idle_for >= IDLE_BEFORE_PING {
                    conn.ping().await?;
                }
                Ok(true)
            })
        })
}

/// The PostgreSQL pool; each connection records its backend's id in `own` as it opens.
async fn open_postgres(url: &str, own: Arc<OwnBackends>) -> StoreResult<AnyPool> {
    Ok(pool_options()
        .max_connections(POSTGRES_CONNECTIONS)
        .after_connect(move |conn, _| {
            let own = own.clone();
            Box::pin(async move {
                let (pid,): (i32,) = sqlx::query_as("SELECT pg_backend_pid()")
                    .fetch_one(&mut *conn)
                    .await?;
                own.record(pid as u32);
                Ok(())
            })
        })
        .connect(url)
        .await?)
}

/// The SQLite pool: WAL, a busy timeout and foreign keys on every connection (set by
/// statement, as the `Any` driver takes options from the URL only).
async fn open_sqlite(url: &str) -> StoreResult<AnyPool> {
    // N.B. parsed as SQLite's own options only to find the file, whose folder is created.
    let options = SqliteConnectOptions::from_str(url)?;
    if let Some(parent) = options.get_filename().parent() {
        if !parent.as_os_str().is_empty() && !Path::new(parent).exists() {
            std::fs::create_dir_all(parent).map_err(|e| StoreError::Db(sqlx::Error::Io(e)))?;
        }
    }
    // `mode=rwc`: create the file if missing.
    let url = if url.contains(":memory:") || url.contains("mode=") {
        url.to_string()
    } else if url.contains('?') {
        format!("{url}&mode=rwc")
    } else {
        format!("{url}?mode=rwc")
    };
    let options = AnyConnectOptions::from_str(&url)?;
    Ok(pool_options()
        .max_connections(8)
        .after_connect(|conn, _| {
            Box::pin(async move {
                // N.B. NORMAL is durable across process crashes in WAL mode; only a power loss
                // can drop the last transactions. The sweeper checkpoints the WAL every second
                // ([`Store::checkpoint_wal`]), off the request path; left to SQLite, every
                // ~1000 pages the commit that crossed the line copied them back and synced the
                // file itself (issue 19: 17 ms for 1-2 % of submissions). The autocheckpoint
                // bound only matters if the sweeper falls behind.
                conn.execute(
                    "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL;
                     PRAGMA busy_timeout = 10000; PRAGMA foreign_keys = ON;
                     PRAGMA wal_autocheckpoint = 16384;",
                )
                .await?;
                Ok(())
            })
        })
        .connect_with(options)
        .await?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sqlite_and_postgres_urls_are_databases_the_store_can_use() {
        for ok in [
            "sqlite:///var/lib/icod.sqlite",
            "SQLITE://x.db",
            "sqlite::memory:",
        ] {
            assert_eq!(Engine::of_url(ok), Ok(Engine::Sqlite), "{ok}");
        }
        for ok in [
            "postgres://postgres@127.0.0.1:5432/postgres",
            "postgresql://u:p@db/icod",
        ] {
            assert_eq!(Engine::of_url(ok), Ok(Engine::Postgres), "{ok}");
        }
        let e = check_database_url("mysql://root@127.0.0.1/icod").unwrap_err();
        assert!(
            e.starts_with("`mysql://` is not") && e.contains("SQLite") && e.contains("PostgreSQL"),
            "{e}"
        );
        let e = check_database_url("icod.sqlite").unwrap_err();
        assert!(e.contains("sqlite://PATH"), "{e}");
    }

    #[test]
    fn urls_are_shown_without_their_password() {
        assert_eq!(
            redacted_url("postgres://icod:s3cr:et@db.lab:5432/icod"),
            "postgres://icod@db.lab:5432/icod"
        );
        assert_eq!(
            redacted_url("postgres://icod@db/icod"),
            "postgres://icod@db/icod"
        );
        assert_eq!(redacted_url("sqlite:///var/x@y.db"), "sqlite:///var/x@y.db");
        assert_eq!(redacted_url("sqlite::memory:"), "sqlite::memory:");
    }

    #[tokio::test]
    async fn open_refuses_another_engine_before_touching_the_disk() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("mysql://{}/db", dir.path().display());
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
