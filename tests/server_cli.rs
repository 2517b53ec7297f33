//! `icod server` as an operator runs it: the real binary, killed with SIGKILL mid-stage and
//! restarted on the same data directory (issue 5: nothing lost, and the worker holding a lease
//! goes on within the grace period).
//!
//! HTTP is spoken by hand (HTTP/1.1, `Connection: close`) to keep the cli crate's dependencies
//! as they are; the server's own API tests use reqwest.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use common::{start_server_on, Proc};

use serde_json::{json, Value};

const ADMIN: &str = "server-cli-test-admin";

/// The server process (killed when dropped) and its address.
struct Server {
    child: Proc,
    addr: String,
}

/// Starts `icod server` on a free loopback port and waits for the line that names it.
fn start(data: &Path) -> Server {
    let (child, url) = start_server_on("127.0.0.1:0", data, ADMIN, &["--lease-seconds", "3"]);
    let addr = url.trim_start_matches("http://").to_string();
    Server { child, addr }
}

struct Reply {
    status: u16,
    body: Vec<u8>,
}

impl Reply {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }
}

/// One request; `key` is the worker key the lease protocol wants (`Icod-Worker-Key`).
fn http(
    server: &Server,
    method: &str,
    path: &str,
    token: &str,
    key: Option<&str>,
    body: Option<&[u8]>,
) -> Reply {
    let mut s = TcpStream::connect(&server.addr).expect("connects");
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let body = body.unwrap_or_default();
    let content_type = if body.first() == Some(&b'{') {
        "application/json"
    } else {
        "application/octet-stream"
    };
    let key = key.map_or(String::new(), |k| format!("Icod-Worker-Key: {k}\r\n"));
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {token}\r\n{key}\
         Content-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        server.addr,
        body.len()
    )
    .unwrap();
    s.write_all(body).unwrap();
    let mut raw = vec![];
    s.read_to_end(&mut raw).unwrap();
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("a complete response");
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    assert!(
        !head
            .to_ascii_lowercase()
            .contains("transfer-encoding: chunked"),
        "{head}"
    );
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    Reply {
        status,
        body: raw[split + 4..].to_vec(),
    }
}

fn post(server: &Server, path: &str, token: &str, key: Option<&str>, body: Value) -> Reply {
    http(
        server,
        "POST",
        path,
        token,
        key,
        Some(body.to_string().as_bytes()),
    )
}

fn sha256_hex(bytes: &[u8]) -> String {
    // N.B. the server rejects a wrong hash, so the test needs the real one: ask the system.
    let mut child = Command::new("sha256sum")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("sha256sum runs");
    child.stdin.take().unwrap().write_all(bytes).unwrap();
    let out = child.wait_with_output().unwrap();
    String::from_utf8(out.stdout).unwrap()[..64].to_string()
}

#[test]
fn a_sigkilled_server_restarts_with_every_row_and_the_lease_goes_on() {
    let data = tempfile::tempdir().unwrap();
    let server = start(data.path());
    let r = post(
        &server,
        "/api/v1/tokens",
        ADMIN,
        None,
        json!({"name": "w", "role": "worker"}),
    );
    assert_eq!(r.status, 201, "{:?}", r.json());
    let wt = r.json()["token"].as_str().unwrap().to_string();
    let spec = json!({
        "name": "sigkill",
        "dataset": {"synthetic": {"seed": 3}},
        "models": {"L": {"preset": "tiny-l"}, "B": {"preset": "tiny-b"}},
        "chain": ["L", "B"],
    });
    let r = post(&server, "/api/v1/chains", ADMIN, None, spec);
    assert_eq!(r.status, 201, "{:?}", r.json());
    let chain_id = r.json()["id"].as_str().unwrap().to_string();
    let r = post(
        &server,
        "/api/v1/workers/register",
        &wt,
        None,
        json!({"name": "w"}),
    );
    let worker = r.json()["id"].as_str().unwrap().to_string();
    let key = r.json()["key"].as_str().unwrap().to_string();
    let lease = |server: &Server| {
        let r = http(
            server,
            "POST",
            &format!("/api/v1/workers/{worker}/lease?wait=2"),
            &wt,
            Some(&key),
            None,
        );
        assert_eq!(r.status, 200, "{:?}", r.json());
        r.json()
    };

    let g1 = lease(&server);
    let l1 = g1["lease_id"].as_str().unwrap().to_string();
    let weights: Vec<u8> = (0..50_000u32).map(|i| (i * 7 % 251) as u8).collect();
    let sha = sha256_hex(&weights);
    let r = http(
        &server,
        "PUT",
        &format!("/api/v1/leases/{l1}/checkpoints?kind=best&model=L&sha256={sha}"),
        &wt,
        Some(&key),
        Some(&weights),
    );
    assert_eq!(r.status, 201, "{:?}", r.json());
    let checkpoint = r.json()["id"].as_str().unwrap().to_string();
    let r = http(
        &server,
        "POST",
        &format!("/api/v1/leases/{l1}/complete"),
        &wt,
        Some(&key),
        None,
    );
    assert_eq!(r.status, 200);
    let g2 = lease(&server);
    assert_eq!(g2["stage"], "s2:L>B");
    let l2 = g2["lease_id"].as_str().unwrap().to_string();
    let s2 = g2["stage_id"].as_str().unwrap().to_string();
    let points: Vec<Value> = (0..20)
        .map(|i| json!({"iteration": i, "key": "loss", "value": 1.0 / (1.0 + i as f64)}))
        .collect();
    let r = post(
        &server,
        &format!("/api/v1/leases/{l2}/metrics"),
        &wt,
        Some(&key),
        json!({ "points": points }),
    );
    assert_eq!(r.status, 200);
    let detail_before = http(
        &server,
        "GET",
        &format!("/api/v1/chains/{chain_id}"),
        ADMIN,
        None,
        None,
    );

    let mut server = server;
    server.child.0.kill().expect("SIGKILL");
    let status = server.child.0.wait().unwrap();
    assert!(!status.success(), "killed, not exited: {status:?}");
    drop(server);
    // Longer than the 3 s lease: without the grace period, l2 would expire at once.
    std::thread::sleep(Duration::from_millis(3500));

    let server = start(data.path());
    let detail = http(
        &server,
        "GET",
        &format!("/api/v1/chains/{chain_id}"),
        ADMIN,
        None,
        None,
    );
    assert_eq!(detail.status, 200);
    assert_eq!(
        detail.json(),
        detail_before.json(),
        "chain and stages unchanged"
    );
    let metrics = http(
        &server,
        "GET",
        &format!("/api/v1/stages/{s2}/metrics"),
        ADMIN,
        None,
        None,
    )
    .json();
    assert_eq!(metrics["series"]["loss"]["total"], 20, "{metrics}");
    let blob = http(
        &server,
        "GET",
        &format!("/api/v1/checkpoints/{checkpoint}/blob"),
        ADMIN,
        None,
        None,
    );
    assert_eq!(blob.status, 200);
    assert!(blob.body == weights, "the checkpoint's bytes survived");

    // The worker never noticed: it goes on with the same lease.
    let r = http(
        &server,
        "POST",
        &format!("/api/v1/leases/{l2}/heartbeat"),
        &wt,
        Some(&key),
        None,
    );
    assert_eq!(r.status, 200, "grace period: {:?}", r.json());
    let r = post(
        &server,
        &format!("/api/v1/leases/{l2}/metrics"),
        &wt,
        Some(&key),
        json!({"points": [{"iteration": 20, "key": "loss", "value": 0.01}]}),
    );
    assert_eq!(r.status, 200);
    let r = http(
        &server,
        "POST",
        &format!("/api/v1/leases/{l2}/complete"),
        &wt,
        Some(&key),
        None,
    );
    assert_eq!(r.status, 200, "{:?}", r.json());
    let g3 = lease(&server);
    assert_eq!(g3["stage"], "s3:L<>B");
    assert_eq!(g3["attempt"], 1);

    // SIGTERM: a graceful stop, exit status 0.
    let mut server = server;
    let pid = server.child.0.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let status = server.child.0.wait().unwrap();
    assert!(status.success(), "{status:?}");
}

/// A database URL of an engine the server cannot use is refused before anything is written
/// (a `postgres://` URL used to become a SQLite file named `postgres:` under the working
/// directory, before the server could use PostgreSQL).
#[test]
fn a_database_url_of_another_engine_is_refused_naming_the_flag() {
    let cwd = tempfile::tempdir().unwrap();
    for args in [
        &["server", "--database-url", "mongodb://127.0.0.1:27017/icod"][..],
        &["token", "list", "--database-url", "mysql://root@db/icod"][..],
    ] {
        let o = common::icod()
            .args(args)
            .arg("--data-dir")
            .arg(cwd.path().join("data"))
            .current_dir(cwd.path())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(
            stderr.contains("--database-url")
                && stderr.contains("supports SQLite")
                && stderr.contains("PostgreSQL"),
            "{args:?}: {stderr}"
        );
        let left: Vec<_> = std::fs::read_dir(cwd.path()).unwrap().collect();
        assert!(left.is_empty(), "{args:?} wrote {left:?}");
    }
}
