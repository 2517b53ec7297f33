//! `spawn_app`: a real server on 127.0.0.1:0 with a temporary database and data dir, in its
//! own tokio runtime so a test can kill it abruptly (`kill`) and start another on the same
//! directory. Logs stay quiet unless `TEST_LOG` is set.
//!
//! The database is a SQLite file in the test's directory, or, with `ICOD_TEST_ENGINE=postgres`
//! and `ICOD_TEST_POSTGRES` set to a PostgreSQL server's URL (`scripts/test-postgres.sh` starts
//! one), a database of its own on that server, named after the directory so that a restarted
//! app finds its data again. Tests that need PostgreSQL whatever the engine (two servers on one
//! database) run whenever `ICOD_TEST_POSTGRES` is set.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, Once};
use std::time::Duration;

use icod_server::{Application, Config};
use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

pub const ADMIN: &str = "test-admin-secret";

static TRACING: Once = Once::new();

fn init_tracing() {
    TRACING.call_once(|| {
        if std::env::var_os("TEST_LOG").is_some() {
            tracing_subscriber::fmt()
                .with_env_filter(tracing_subscriber::EnvFilter::new("info"))
                .with_test_writer()
                .init();
        }
    });
}

pub struct TestApp {
    pub base: String,
    pub client: reqwest::Client,
    pub dir: Arc<tempfile::TempDir>,
    /// The database the app keeps its state in.
    pub database_url: String,
    pub bootstrap_token: Option<String>,
    /// Worker keys by worker id and by the lease ids granted to those workers, so that each
    /// request of the lease protocol is sent as the worker that holds the lease.
    keys: Mutex<HashMap<String, String>>,
    /// The newest registered worker's key: used for lease ids the app never granted.
    last_key: Mutex<Option<String>>,
    runtime: Option<tokio::runtime::Runtime>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    served: Option<tokio::task::JoinHandle<Result<(), icod_server::StartError>>>,
}

/// The PostgreSQL server the suite runs against, if any (`ICOD_TEST_POSTGRES`).
pub fn test_postgres() -> Option<String> {
    std::env::var("ICOD_TEST_POSTGRES")
        .ok()
        .filter(|u| !u.is_empty())
}

/// Whether a test that needs PostgreSQL can run (`ICOD_TEST_POSTGRES` set); says it was
/// skipped when not.
pub fn postgres_or_skip() -> bool {
    let there = test_postgres().is_some();
    if !there {
        eprintln!("skipped: set ICOD_TEST_POSTGRES (scripts/test-postgres.sh) to run it");
    }
    there
}

/// Whether the suite runs on PostgreSQL (`ICOD_TEST_ENGINE=postgres`).
fn on_postgres() -> bool {
    match std::env::var("ICOD_TEST_ENGINE").as_deref() {
        Ok("postgres") => {
            assert!(
                test_postgres().is_some(),
                "ICOD_TEST_ENGINE=postgres needs ICOD_TEST_POSTGRES"
            );
            true
        }
        Ok("sqlite") | Err(_) => false,
        Ok(other) => panic!("ICOD_TEST_ENGINE is sqlite or postgres, not {other:?}"),
    }
}

/// A database of its own on the suite's PostgreSQL server for the test whose directory is
/// `dir` (created by [`create_test_database`]).
pub fn postgres_database_url(dir: &std::path::Path) -> String {
    let server = test_postgres().expect("ICOD_TEST_POSTGRES is set");
    let name = &sha256_hex(dir.to_string_lossy().as_bytes())[..20];
    let (base, _) = server
        .rsplit_once('/')
        .expect("ICOD_TEST_POSTGRES is postgres://USER@HOST:PORT/DATABASE");
    format!("{base}/icod_{name}")
}

/// The database of the test whose directory is `dir`: see the module docs.
pub fn test_database_url(dir: &std::path::Path) -> String {
    if on_postgres() {
        postgres_database_url(dir)
    } else {
        format!("sqlite://{}", dir.join("test.sqlite").display())
    }
}

/// Creates the PostgreSQL database `url` names, unless it exists; a SQLite store creates its
/// file itself.
pub async fn create_test_database(url: &str) {
    if !url.starts_with("postgres") {
        return;
    }
    let server = test_postgres().expect("a PostgreSQL database needs ICOD_TEST_POSTGRES");
    let name = url.rsplit_once('/').expect("a database name").1;
    sqlx::any::install_default_drivers();
    let pool = sqlx::AnyPool::connect(&server)
        .await
        .expect("ICOD_TEST_POSTGRES answers");
    let exists: Option<(i64,)> = sqlx::query_as("SELECT 1 FROM pg_database WHERE datname = $1")
        .bind(name)
        .fetch_optional(&pool)
        .await
        .unwrap();
    if exists.is_none() {
        sqlx::query(&format!("CREATE DATABASE {name}"))
            .execute(&pool)
            .await
            .unwrap();
    }
    pool.close().await;
}

/// Short leases and a fast sweeper, so expiry tests take a second or two.
pub fn test_config(dir: &tempfile::TempDir) -> Config {
    Config {
        bind: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.path().to_path_buf(),
        database_url: Some(test_database_url(dir.path())),
        lease_duration: Duration::from_secs(30),
        sweep_interval: Duration::from_millis(100),
        retry_backoff: Duration::from_millis(200),
        max_checkpoint_bytes: 1 << 20,
        admin_token: Some(ADMIN.to_string()),
        ..Config::default()
    }
}

pub async fn spawn_app() -> TestApp {
    spawn_app_with(Arc::new(tempfile::tempdir().unwrap()), |_| {}).await
}

pub async fn spawn_app_with(
    dir: Arc<tempfile::TempDir>,
    edit: impl FnOnce(&mut Config),
) -> TestApp {
    init_tracing();
    let mut config = test_config(&dir);
    edit(&mut config);
    let database_url = config.database_url();
    create_test_database(&database_url).await;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let app = runtime
        .spawn(Application::build(config))
        .await
        .unwrap()
        .expect("server builds");
    let base = format!("http://{}", app.local_addr());
    let bootstrap_token = app.bootstrap_token().map(String::from);
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let served = runtime.spawn(app.run_until(async move {
        let _ = stopped.await;
    }));
    TestApp {
        base,
        client: reqwest::Client::new(),
        dir,
        database_url,
        bootstrap_token,
        keys: Mutex::default(),
        last_key: Mutex::default(),
        runtime: Some(runtime),
        stop: Some(stop),
        served: Some(served),
    }
}

impl Drop for TestApp {
    fn drop(&mut self) {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

/// A response: status and JSON body (`Value::Null` when empty or not JSON).
/// What a killed test app knew of its workers' keys.
pub struct WorkerKeys(HashMap<String, String>, Option<String>);

#[derive(Debug)]
pub struct Reply {
    pub status: StatusCode,
    pub body: Value,
    pub content_type: Option<String>,
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// A pool on the app's database, for reading or editing what the API does not show.
    pub async fn database(&self) -> sqlx::AnyPool {
        sqlx::any::install_default_drivers();
        sqlx::AnyPool::connect(&self.database_url).await.unwrap()
    }

    /// Stops the server like SIGKILL would: every task dropped mid-flight, nothing flushed.
    /// Kills the server as SIGKILL would; returns the workers' keys (kept in the database),
    /// for [`TestApp::adopt_keys`] on the server restarted on the same data.
    pub fn kill(mut self) -> WorkerKeys {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
        WorkerKeys(
            std::mem::take(&mut *self.keys.lock().unwrap()),
            self.last_key.lock().unwrap().take(),
        )
    }

    /// Acts for the workers of a killed server's test app from now on.
    pub fn adopt_keys(&self, keys: WorkerKeys) {
        *self.keys.lock().unwrap() = keys.0;
        *self.last_key.lock().unwrap() = keys.1;
    }

    /// Graceful shutdown; returns what `run_until` returned.
    pub async fn stop(mut self) -> Result<(), icod_server::StartError> {
        self.stop.take().unwrap().send(()).unwrap();
        self.served.take().unwrap().await.unwrap()
    }

    /// The key of the worker a lease-protocol path acts for: the worker named in a lease poll,
    /// the holder of a lease this app granted, else the newest registered worker.
    pub fn key_for(&self, path: &str) -> Option<String> {
        let keys = self.keys.lock().unwrap();
        let id = path
            .strip_prefix("/api/v1/workers/")
            .or_else(|| path.strip_prefix("/api/v1/leases/"))
            .and_then(|rest| rest.split(['/', '?']).next())?;
        keys.get(id)
            .cloned()
            .or_else(|| self.last_key.lock().unwrap().clone())
    }

    pub async fn send(
        &self,
        method: Method,
        path: &str,
        token: Option<&str>,
        body: Option<Value>,
    ) -> Reply {
        let key = self.key_for(path);
        self.send_as(method, path, token, key.as_deref(), body)
            .await
    }

    /// `send` as the worker holding `key` (none: no `Icod-Worker-Key` header).
    pub async fn send_as(
        &self,
        method: Method,
        path: &str,
        token: Option<&str>,
        key: Option<&str>,
        body: Option<Value>,
    ) -> Reply {
        let mut req = self.client.request(method, self.url(path));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        if let Some(k) = key {
            req = req.header("Icod-Worker-Key", k);
        }
        if let Some(b) = body {
            req = req.json(&b);
        }
        let r = reply(req.send().await.expect("request sent")).await;
        if let (Some(k), Some(lease)) = (key, r.body["lease_id"].as_str()) {
            if path.contains("/lease?") || path.ends_with("/lease") {
                self.keys
                    .lock()
                    .unwrap()
                    .insert(lease.to_string(), k.to_string());
            }
        }
        r
    }

    /// The key the worker `id` got at registration.
    pub fn worker_key(&self, id: &str) -> String {
        self.keys.lock().unwrap()[id].clone()
    }

    pub async fn get(&self, path: &str, token: &str) -> Reply {
        self.send(Method::GET, path, Some(token), None).await
    }

    pub async fn post(&self, path: &str, token: &str, body: Value) -> Reply {
        self.send(Method::POST, path, Some(token), Some(body)).await
    }

    pub async fn post_empty(&self, path: &str, token: &str) -> Reply {
        self.send(Method::POST, path, Some(token), None).await
    }

    pub async fn token(&self, role: &str) -> String {
        let r = self
            .post(
                "/api/v1/tokens",
                ADMIN,
                json!({"name": format!("test {role}"), "role": role}),
            )
            .await;
        assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
        r.body["token"].as_str().unwrap().to_string()
    }

    /// Submits a spec; returns the chain detail.
    pub async fn submit(&self, spec: Value) -> Value {
        let r = self.post("/api/v1/chains", ADMIN, spec).await;
        assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
        r.body
    }

    pub async fn register(&self, worker_token: &str, name: &str) -> String {
        let r = self
            .register_as(worker_token, json!({ "name": name }))
            .await;
        assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
        r.body["id"].as_str().unwrap().to_string()
    }

    /// Registers a worker describing itself with `body`; acts for it from now on when the
    /// server accepts it.
    pub async fn register_as(&self, worker_token: &str, body: Value) -> Reply {
        let r = self
            .post("/api/v1/workers/register", worker_token, body)
            .await;
        if let (Some(id), Some(key)) = (r.body["id"].as_str(), r.body["key"].as_str()) {
            self.remember_key(id, key);
        }
        r
    }

    /// Acts for worker `id` with `key` from now on (what [`TestApp::register`] does).
    pub fn remember_key(&self, id: &str, key: &str) {
        self.keys
            .lock()
            .unwrap()
            .insert(id.to_string(), key.to_string());
        *self.last_key.lock().unwrap() = Some(key.to_string());
    }

    /// Long-polls for at most `wait` seconds: the grant, or `None` on 204.
    pub async fn lease(&self, worker_token: &str, worker: &str, wait: u64) -> Option<Value> {
        let r = self
            .post_empty(
                &format!("/api/v1/workers/{worker}/lease?wait={wait}"),
                worker_token,
            )
            .await;
        match r.status {
            StatusCode::OK => Some(r.body),
            StatusCode::NO_CONTENT => None,
            s => panic!("lease answered {s}: {:?}", r.body),
        }
    }

    pub async fn put_checkpoint(
        &self,
        worker_token: &str,
        lease: &str,
        kind: &str,
        model: &str,
        sha256: &str,
        bytes: Vec<u8>,
    ) -> Reply {
        let key = self.key_for(&format!("/api/v1/leases/{lease}"));
        let at = Upload {
            key: key.as_deref(),
            iteration: 1,
            sha256: Some(sha256),
        };
        self.put_checkpoint_as(worker_token, at, lease, kind, model, bytes)
            .await
    }

    /// Uploads `bytes` as a checkpoint, as `at` says.
    pub async fn put_checkpoint_as(
        &self,
        worker_token: &str,
        at: Upload<'_>,
        lease: &str,
        kind: &str,
        model: &str,
        bytes: Vec<u8>,
    ) -> Reply {
        let Upload {
            key,
            iteration,
            sha256,
        } = at;
        let sha256 = sha256.map_or_else(|| sha256_hex(&bytes), String::from);
        let path = format!(
            "/api/v1/leases/{lease}/checkpoints?kind={kind}&model={model}&sha256={sha256}&iteration={iteration}"
        );
        let mut req = self.client.put(self.url(&path)).bearer_auth(worker_token);
        if let Some(k) = key {
            req = req.header("Icod-Worker-Key", k);
        }
        reply(req.body(bytes).send().await.expect("request sent")).await
    }

    /// Rows per table, read straight from the database file; `metrics` is the points stored,
    /// unpacked from `metric_packs`' rows.
    pub async fn counts(&self) -> BTreeMap<String, i64> {
        let pool = self.database().await;
        let mut out = BTreeMap::new();
        for table in [
            "tokens",
            "chains",
            "stages",
            "stage_deps",
            "workers",
            "leases",
            "checkpoints",
            "checkpoint_consumers",
            "metric_packs",
            "discarded_metrics",
            "weights",
        ] {
            let (n,): (i64,) = sqlx::query_as(&format!("SELECT COUNT(*) FROM {table}"))
                .fetch_one(&pool)
                .await
                .unwrap();
            out.insert(table.to_string(), n);
        }
        let packs: Vec<(String,)> = sqlx::query_as("SELECT points FROM metric_packs")
            .fetch_all(&pool)
            .await
            .unwrap();
        let points = packs
            .iter()
            .map(|(text,)| icod_server::store::packs::unpack(text).unwrap().len() as i64)
            .sum();
        out.insert("metrics".to_string(), points);
        pool.close().await;
        out
    }

    /// One value from the database, for assertions on columns the API does not show.
    pub async fn scalar(&self, sql: &str) -> Value {
        let pool = self.database().await;
        let row: (Option<String>,) = sqlx::query_as(sql).fetch_one(&pool).await.unwrap();
        pool.close().await;
        row.0.map(Value::String).unwrap_or(Value::Null)
    }

    /// Files under `DATA_DIR/sub`, recursively.
    pub fn files_under(&self, sub: &str) -> Vec<PathBuf> {
        fn walk(dir: &std::path::Path, out: &mut Vec<PathBuf>) {
            if let Ok(entries) = std::fs::read_dir(dir) {
                for e in entries.flatten() {
                    let p = e.path();
                    if p.is_dir() {
                        walk(&p, out);
                    } else {
                        out.push(p);
                    }
                }
            }
        }
        let mut out = vec![];
        walk(&self.dir.path().join(sub), &mut out);
        out.sort();
        out
    }
}

/// A dashboard page as the browser gets it, with `cookie` as the session's token.
pub async fn html(app: &TestApp, path: &str, cookie: Option<&str>) -> (StatusCode, String) {
    let mut req = app.client.get(app.url(path));
    if let Some(c) = cookie {
        req = req.header("cookie", format!("icod_token={c}"));
    }
    let r = req.send().await.unwrap();
    (r.status(), r.text().await.unwrap())
}

pub async fn reply(r: reqwest::Response) -> Reply {
    let status = r.status();
    let content_type = r
        .headers()
        .get(reqwest::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(String::from);
    let text = r.text().await.unwrap_or_default();
    let body = serde_json::from_str(&text).unwrap_or(Value::Null);
    Reply {
        status,
        body,
        content_type,
    }
}

/// A chain of tiny models with few iterations; `chain` names them.
pub fn spec(name: &str, chain: &[&str]) -> Value {
    let presets = ["tiny-l", "tiny-b", "tiny-m", "tiny-s"];
    let models: serde_json::Map<String, Value> = chain
        .iter()
        .enumerate()
        .map(|(i, m)| (m.to_string(), json!({ "preset": presets[i % 4] })))
        .collect();
    json!({
        "name": name,
        "dataset": { "synthetic": { "seed": 1 } },
        "models": models,
        "chain": chain,
        "s1": { "iterations": 10 },
    })
}

/// How a checkpoint is uploaded: as which worker, of which iteration, announcing which hash
/// (`None`: the body's own).
#[derive(Debug, Clone, Copy)]
pub struct Upload<'a> {
    pub key: Option<&'a str>,
    pub iteration: i64,
    pub sha256: Option<&'a str>,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

pub fn stage_named<'a>(chain: &'a Value, name: &str) -> &'a Value {
    chain["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .unwrap_or_else(|| panic!("no stage {name} in {chain}"))
}
