//! Checkpoint blobs on S3-compatible object storage (issue 19): `icod server --blobs
//! s3://bucket/prefix` against a real S3-API server, moto's server mode (PyPI `moto[server]`,
//! which `.ci/run` installs), started by the test on a free loopback port.
//!
//! A whole chain runs with its blobs in the bucket (uploads verified, downloads verified by the
//! worker and by `icod fetch`), a cut-off upload leaves nothing published nor staged, and bad
//! or unreachable `--blobs` settings are refused at startup.

mod common;

use std::net::TcpListener;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;

const ADMIN: &str = "s3-blobs-test-admin";
const BUCKET: &str = "icod-test";
const PREFIX: &str = "lab/ckpts";

/// moto's S3 server on a free port; the endpoint URL.
fn start_moto() -> (Proc, String) {
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let child = Command::new("moto_server")
        .args(["-H", "127.0.0.1", "-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| {
            panic!(
                "moto_server could not start ({e}): the S3 tests need moto's server \
                 (`pip install 'moto[server]'`; .ci/run installs it)"
            )
        });
    let endpoint = format!("http://127.0.0.1:{port}");
    let rt = runtime();
    let client = reqwest::Client::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if rt.block_on(client.get(&endpoint).send()).is_ok() {
            break;
        }
        assert!(Instant::now() < deadline, "moto_server did not answer");
        std::thread::sleep(Duration::from_millis(100));
    }
    let created = rt
        .block_on(client.put(format!("{endpoint}/{BUCKET}")).send())
        .unwrap();
    assert!(created.status().is_success(), "create bucket: {created:?}");
    (Proc(child), endpoint)
}

/// The keys under `prefix` in the bucket (moto answers ListObjectsV2 without signatures).
fn keys(endpoint: &str, prefix: &str) -> Vec<String> {
    let url = format!("{endpoint}/{BUCKET}?list-type=2&prefix={prefix}");
    let xml = runtime()
        .block_on(async { reqwest::get(&url).await?.text().await })
        .unwrap();
    xml.split("<Key>")
        .skip(1)
        .map(|s| s.split("</Key>").next().unwrap().to_string())
        .collect()
}

/// Multipart uploads begun and neither completed nor aborted.
fn open_uploads(endpoint: &str) -> usize {
    let url = format!("{endpoint}/{BUCKET}?uploads");
    let xml = runtime()
        .block_on(async { reqwest::get(&url).await?.text().await })
        .unwrap();
    xml.matches("<Upload>").count()
}

/// The environment that points a server at the S3 server `endpoint`, as AWS tools read it.
fn s3_vars(endpoint: &str) -> [(&'static str, &str); 4] {
    [
        ("AWS_ENDPOINT_URL", endpoint),
        ("AWS_ACCESS_KEY_ID", "test"),
        ("AWS_SECRET_ACCESS_KEY", "test"),
        ("AWS_REGION", "us-east-1"),
    ]
}

/// `icod server --blobs s3://BUCKET/PREFIX` on a free port, its URL once it listens.
fn start_server(data: &Path, endpoint: &str) -> (Proc, String) {
    let blobs = format!("s3://{BUCKET}/{PREFIX}/");
    start_server_with_env(
        "127.0.0.1:0",
        data,
        ADMIN,
        &["--lease-seconds", "6", "--blobs", &blobs],
        &s3_vars(endpoint),
    )
}

#[test]
fn a_chain_runs_with_its_blobs_in_the_bucket_and_a_cut_off_upload_publishes_nothing() {
    let (_moto, endpoint) = start_moto();
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server(&data, &endpoint);
    let token = worker_token(&data);
    let spec_file = tmp.path().join("tiny.toml");
    std::fs::write(&spec_file, TINY).unwrap();
    let (worker, log) = start_worker(&url, &token, "w1", tmp.path());
    let id = submit(&spec_file, &url, ADMIN);
    wait_for_chain(&url, ADMIN, &id, 3, Duration::from_secs(180), &[&log]);
    drop(worker);

    // Every checkpoint's blob is in the bucket at its content address, nothing is staged,
    // and nothing is on the server's disk.
    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let rt = runtime();
    let chain = rt.block_on(client.chain(&id)).unwrap();
    // The checkpoints' blobs, and the candidates' that were scored and not chosen.
    let mut shas = std::collections::BTreeSet::new();
    for stage in &chain.stages {
        for c in rt.block_on(client.stage_checkpoints(&stage.id)).unwrap() {
            shas.insert(c.sha256);
        }
        shas.extend(stage.evaluations.iter().map(|e| e.sha256.clone()));
    }
    assert!(shas.len() >= 3, "{shas:?}");
    let stored = keys(&endpoint, &format!("{PREFIX}/"));
    let expected: Vec<String> = shas
        .iter()
        .map(|s| format!("{PREFIX}/{}/{}", &s[..2], &s[2..]))
        .collect();
    assert_eq!(
        stored, expected,
        "the bucket holds exactly the checkpoints' and candidates' blobs"
    );
    assert_eq!(open_uploads(&endpoint), 0);
    assert!(!data.join("blobs").exists() || walk(&data.join("blobs")) == 0);

    // `icod fetch` downloads the student through the server, verified by its hash.
    let out = tmp.path().join("S.safetensors");
    fetch(&url, ADMIN, &id, "S", &out);
    use sha2::Digest;
    let fetched = hex::encode(sha2::Sha256::digest(std::fs::read(&out).unwrap()));
    assert!(
        shas.contains(&fetched),
        "fetched {fetched}, not a stored checkpoint"
    );

    // A worker whose upload is cut off after more than one part (6 MiB > S3's 5 MiB part).
    let spec2 = tmp.path().join("other.toml");
    std::fs::write(&spec2, TINY.replace("seed = 5", "seed = 6")).unwrap();
    submit(&spec2, &url, ADMIN);
    let reply = rt.block_on(cut_off_upload(&url, &token));
    assert!(
        reply.is_err() || reply.as_ref().unwrap().is_client_error(),
        "{reply:?}"
    );
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(
        keys(&endpoint, &format!("{PREFIX}/")),
        expected,
        "nothing published or staged"
    );
    assert_eq!(
        open_uploads(&endpoint),
        0,
        "the multipart upload was aborted"
    );
}

/// Two `icod server`s on one PostgreSQL database, their blobs in one bucket, a worker on each:
/// a chain submitted to one runs to the end through both, and either serves every checkpoint
/// (issue 19). Runs when `ICOD_TEST_POSTGRES` names a PostgreSQL server (.ci/run starts one).
#[test]
fn a_chain_runs_across_two_servers_on_one_postgres_database_with_blobs_in_the_bucket() {
    let Some(pg) = std::env::var("ICOD_TEST_POSTGRES")
        .ok()
        .filter(|u| !u.is_empty())
    else {
        eprintln!("skipped: set ICOD_TEST_POSTGRES (scripts/test-postgres.sh) to run it");
        return;
    };
    let name = format!(
        "icod_two_servers_{}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos()
    );
    let made = Command::new("psql")
        .args([&pg, "-q", "-c", &format!("CREATE DATABASE {name}")])
        .status()
        .expect("psql runs");
    assert!(made.success(), "CREATE DATABASE {name}");
    let database = format!("{}/{name}", pg.rsplit_once('/').unwrap().0);

    let (_moto, endpoint) = start_moto();
    let tmp = tempfile::tempdir().unwrap();
    let blobs = format!("s3://{BUCKET}/two-servers/");
    let server = |data: &str| {
        start_server_with_env(
            "127.0.0.1:0",
            &tmp.path().join(data),
            ADMIN,
            &[
                "--lease-seconds",
                "6",
                "--blobs",
                &blobs,
                "--database-url",
                &database,
            ],
            &s3_vars(&endpoint),
        )
    };
    let (_a, url_a) = server("a");
    let (_b, url_b) = server("b");
    let token = ok(
        icod()
            .args(["token", "create", "--role", "worker", "--name", "w"])
            .args(["--database-url", &database])
            .arg("--data-dir")
            .arg(tmp.path().join("a"))
            .output()
            .unwrap(),
        "icod token create",
    )
    .trim()
    .to_string();
    let (_w1, log1) = start_worker(&url_a, &token, "on-a", tmp.path());
    let (_w2, log2) = start_worker(&url_b, &token, "on-b", tmp.path());
    let spec_file = tmp.path().join("tiny.toml");
    std::fs::write(&spec_file, TINY.replace("seed = 5", "seed = 7")).unwrap();
    let id = submit(&spec_file, &url_a, ADMIN);
    wait_for_chain(
        &url_b,
        ADMIN,
        &id,
        3,
        Duration::from_secs(240),
        &[
            &log1,
            &log2,
            &server_log(&tmp.path().join("a")),
            &server_log(&tmp.path().join("b")),
        ],
    );

    // Both servers tell the same chain, and serve each checkpoint from the one bucket.
    let rt = runtime();
    let a = icod_worker::Client::new(&url_a, ADMIN).unwrap();
    let b = icod_worker::Client::new(&url_b, ADMIN).unwrap();
    let (chain_a, chain_b) = (
        rt.block_on(a.chain(&id)).unwrap(),
        rt.block_on(b.chain(&id)).unwrap(),
    );
    assert_eq!(chain_a, chain_b);
    let mut shas = std::collections::BTreeSet::new();
    for stage in &chain_a.stages {
        for c in rt.block_on(a.stage_checkpoints(&stage.id)).unwrap() {
            shas.insert(c.sha256);
        }
        shas.extend(stage.evaluations.iter().map(|e| e.sha256.clone()));
    }
    let stored = keys(&endpoint, "two-servers/");
    let expected: Vec<String> = shas
        .iter()
        .map(|s| format!("two-servers/{}/{}", &s[..2], &s[2..]))
        .collect();
    assert_eq!(stored, expected, "the bucket holds the checkpoints' blobs");
    use sha2::Digest;
    for url in [&url_a, &url_b] {
        let out = tmp.path().join("S.safetensors");
        fetch(url, ADMIN, &id, "S", &out);
        let fetched = hex::encode(sha2::Sha256::digest(std::fs::read(&out).unwrap()));
        assert!(shas.contains(&fetched), "{url} served {fetched}");
    }
    // Every stage was trained by one of the two workers, each registered through its own
    // server into the one database.
    let workers = rt.block_on(b.workers()).unwrap();
    let names: std::collections::BTreeSet<&str> = workers.iter().map(|w| w.name.as_str()).collect();
    assert_eq!(names, ["on-a", "on-b"].into_iter().collect());
}

fn walk(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .map(|e| {
                    let p = e.unwrap().path();
                    if p.is_dir() {
                        walk(&p)
                    } else {
                        1
                    }
                })
                .sum()
        })
        .unwrap_or(0)
}

/// Registers a worker, leases the queued S1, and starts a checkpoint upload whose body fails
/// after 6 MiB. The server's status, or the send error when it hung up first.
async fn cut_off_upload(url: &str, token: &str) -> Result<reqwest::StatusCode, reqwest::Error> {
    let http = reqwest::Client::new();
    let me: serde_json::Value = http
        .post(format!("{url}/api/v1/workers/register"))
        .bearer_auth(token)
        .json(&serde_json::json!({ "name": "cut" }))
        .send()
        .await?
        .json()
        .await?;
    let (worker, key) = (me["id"].as_str().unwrap(), me["key"].as_str().unwrap());
    let grant: serde_json::Value = http
        .post(format!("{url}/api/v1/workers/{worker}/lease?wait=10"))
        .bearer_auth(token)
        .header("Icod-Worker-Key", key)
        .send()
        .await?
        .json()
        .await?;
    let lease = grant["lease_id"].as_str().expect("a stage is granted");
    let chunk = vec![7u8; 1 << 20];
    let body = futures_stream(chunk);
    let sha = "0".repeat(64);
    let r = http
        .put(format!(
            "{url}/api/v1/leases/{lease}/checkpoints?kind=best&model=L&sha256={sha}&iteration=1"
        ))
        .bearer_auth(token)
        .header("Icod-Worker-Key", key)
        .body(reqwest::Body::wrap_stream(body))
        .send()
        .await?;
    Ok(r.status())
}

/// Six chunks of `chunk`, then an error: a client that dies mid-upload.
fn futures_stream(
    chunk: Vec<u8>,
) -> impl futures_util::Stream<Item = Result<Vec<u8>, std::io::Error>> + Send + 'static {
    let mut left = 6;
    let chunk = std::sync::Arc::new(chunk);
    futures_util::stream::poll_fn(move |_| {
        if left == 0 {
            return std::task::Poll::Ready(Some(Err(std::io::Error::other("client died"))));
        }
        left -= 1;
        std::task::Poll::Ready(Some(Ok(chunk.to_vec())))
    })
}

#[test]
fn bad_or_unreachable_blob_stores_are_refused_at_startup() {
    let tmp = tempfile::tempdir().unwrap();
    let o = icod()
        .args([
            "server",
            "--bind",
            "127.0.0.1:0",
            "--blobs",
            "gs://bucket/x",
        ])
        .arg("--data-dir")
        .arg(tmp.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--blobs") && err.contains("must start with s3://"),
        "{err}"
    );

    // A bucket on a port nothing listens on.
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut c = icod();
    c.args([
        "server",
        "--bind",
        "127.0.0.1:0",
        "--blobs",
        "s3://nowhere-bucket/p",
    ])
    .arg("--data-dir")
    .arg(tmp.path())
    .env("AWS_EC2_METADATA_DISABLED", "true");
    c.envs(s3_vars(&format!("http://127.0.0.1:{port}")));
    let o = c.output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--blobs: cannot reach the blob store s3://nowhere-bucket/p"),
        "{err}"
    );
}
