//! Chaos: a two-model chain (S1, S2 and S3 on tiny models) runs on a real `icod server` and two
//! real `icod worker` processes while the test SIGKILLs workers and the server at seeded
//! moments and restarts them (workers with the same cache, the server on the same port and
//! data dir). The promise under test is "no lost work": the chain finishes, every stage's
//! `loss` series holds each iteration once, every attempt continues where its resume
//! checkpoint left off, no kill costs more than one resume interval, and every stored blob
//! still hashes to its sha256.
//!
//! The workers talk to the server through a small TCP proxy in this test, one listener per
//! worker. It tells which worker holds a lease (who sends lease calls), and it can stall a
//! checkpoint upload halfway through its body, so a kill lands while an upload is provably in
//! flight rather than by luck.
//!
//! `ICOD_CHAOS_SEED` picks the schedule (default [`DEFAULT_SEED`]); it is printed at the start
//! and in every failure message.

mod common;

use std::collections::{BTreeMap, VecDeque};
use std::fmt::Write as _;
use std::fs::OpenOptions;
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

use common::{icod, ok, strip_ansi, Proc};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use sha2::{Digest, Sha256};

const ADMIN: &str = "chaos-test-admin";
const DEFAULT_SEED: u64 = 13;
const LEASE_SECONDS: u64 = 4;
/// A resume checkpoint every this many iterations: the most work a kill may cost.
const RESUME_EVERY: i64 = 5;
/// Validation (and so a best checkpoint) every this many iterations, well before a stage's end:
/// a kill after a mid-stage best is what a resumed attempt must survive.
const EVAL_EVERY: i64 = 10;
/// S1, S2, S3. Long enough for each stage's share of the kills, each of which waits for a new
/// resume checkpoint (see [`Chaos::gates_hold`]).
const ITERATIONS: [i64; 3] = [60, 40, 50];
const STAGES: [&str; 3] = ["S1", "S2", "S3"];
const MIN_WORKER_KILLS: usize = 10;
const MIN_SERVER_KILLS: usize = 4;
const MIN_S3_KILLS: usize = 2;
const MIN_UPLOAD_KILLS: usize = 1;
/// The whole run, chain and checks, must fit in 5 minutes on a 2-core machine.
const CHAIN_DEADLINE: Duration = Duration::from_secs(270);

fn spec() -> String {
    let [s1, s2, s3] = ITERATIONS;
    format!(
        r#"
name = "chaos"
chain = ["L", "S"]

[dataset.synthetic]
seed = 5
houses = 2
unseen_houses = 1
paths_per_house = 6

[models.L]
preset = "tiny-s"

[models.S]
preset = "tiny-s"

[s1]
iterations = {s1}
batch_size = 4
eval_every = {EVAL_EVERY}
eval_episodes = 6
resume_every = {RESUME_EVERY}
seed = 2

[s2]
iterations = {s2}
batch_size = 4
eval_every = {EVAL_EVERY}
eval_episodes = 6
resume_every = {RESUME_EVERY}
teacher_forcing_only = 1

[s3]
iterations = {s3}
batch_size = 4
lr = 1e-4
eval_every = {EVAL_EVERY}
eval_episodes = 6
resume_every = {RESUME_EVERY}
"#
    )
}

// ---------------------------------------------------------------------------------------------
// The proxy.

/// What the proxy tells the test once it has stalled an upload mid-body.
#[derive(Debug)]
struct Stall {
    worker: usize,
    /// The request line, e.g. `PUT /api/v1/leases/…/checkpoints?kind=resume&model=L&… HTTP/1.1`.
    request: String,
    /// Body bytes forwarded before the stall, and the body's length.
    sent: usize,
    length: usize,
}

struct Proxy {
    upstream: SocketAddr,
    /// The next checkpoint upload (of either worker) is stalled; cleared by the one it catches.
    armed: AtomicBool,
    /// Ends a stall: set by the test once it has killed whoever was in the middle of it.
    release: AtomicBool,
    stalls: Mutex<mpsc::Sender<Stall>>,
    /// When each worker last sent a lease call (heartbeat, metrics, upload, complete).
    last_lease_call: Mutex<[Option<Instant>; 2]>,
}

const UPLOAD: &[u8] = b"PUT /api/v1/leases/";
const LEASE_CALL: &[u8] = b"POST /api/v1/leases/";

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

fn content_length(head: &[u8]) -> Option<usize> {
    let head = String::from_utf8_lossy(head).to_ascii_lowercase();
    let at = head.find("\r\ncontent-length:")? + "\r\ncontent-length:".len();
    head[at..].lines().next()?.trim().parse().ok()
}

impl Proxy {
    /// Listens on a free loopback port for `worker`; returns the port.
    fn listen(self: &Arc<Self>, worker: usize) -> u16 {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let proxy = self.clone();
        std::thread::spawn(move || {
            for client in listener.incoming() {
                let Ok(client) = client else { continue };
                let proxy = proxy.clone();
                std::thread::spawn(move || proxy.serve(worker, client));
            }
        });
        port
    }

    fn arm(&self) {
        self.release.store(false, Ordering::SeqCst);
        self.armed.store(true, Ordering::SeqCst);
    }

    /// The one worker that sent a lease call within the last `within`, if exactly one did.
    fn busy(&self, within: Duration) -> Option<usize> {
        let last = self.last_lease_call.lock().unwrap();
        let busy: Vec<usize> = (0..2)
            .filter(|&w| last[w].is_some_and(|t| t.elapsed() < within))
            .collect();
        (busy.len() == 1).then(|| busy[0])
    }

    /// One client connection: a fresh connection to the server (so a restarted server on the
    /// same port is reached by the next client connection), bytes pumped both ways.
    fn serve(&self, worker: usize, client: TcpStream) {
        // N.B. the server is down: dropping the client's connection is what a dead server does.
        let Ok(server) = TcpStream::connect_timeout(&self.upstream, Duration::from_secs(2)) else {
            return;
        };
        let _ = client.set_nodelay(true);
        let _ = server.set_nodelay(true);
        let closed = Arc::new(AtomicBool::new(false));
        let (mut from_server, mut to_client) =
            (server.try_clone().unwrap(), client.try_clone().unwrap());
        let down_closed = closed.clone();
        std::thread::spawn(move || {
            let _ = std::io::copy(&mut from_server, &mut to_client);
            down_closed.store(true, Ordering::SeqCst);
            let _ = from_server.shutdown(Shutdown::Both);
            let _ = to_client.shutdown(Shutdown::Both);
        });
        self.pump_up(worker, &client, &server, &closed);
        closed.store(true, Ordering::SeqCst);
        let _ = client.shutdown(Shutdown::Both);
        let _ = server.shutdown(Shutdown::Both);
    }

    /// Client → server, watching for lease calls and (when armed) a checkpoint upload.
    fn pump_up(
        &self,
        worker: usize,
        mut client: &TcpStream,
        mut server: &TcpStream,
        closed: &AtomicBool,
    ) {
        // The stream's last bytes, already forwarded, so a request line split over two reads is
        // still seen; shorter than UPLOAD, so no whole upload request line is ever seen twice.
        let mut tail: Vec<u8> = Vec::new();
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            let n = match client.read(&mut buf) {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            let chunk = &buf[..n];
            let mut hay = std::mem::take(&mut tail);
            let old = hay.len();
            hay.extend_from_slice(chunk);
            if find(&hay, LEASE_CALL).is_some() || find(&hay, UPLOAD).is_some() {
                self.last_lease_call.lock().unwrap()[worker] = Some(Instant::now());
            }
            if let Some(at) = find(&hay, UPLOAD) {
                if self.armed.swap(false, Ordering::SeqCst) {
                    let start = at.saturating_sub(old);
                    if server.write_all(&chunk[..start]).is_err() {
                        return;
                    }
                    let captured = chunk[start..].to_vec();
                    self.stall(worker, client, server, closed, captured);
                    return;
                }
            }
            if server.write_all(chunk).is_err() {
                return;
            }
            tail = hay[hay.len().saturating_sub(UPLOAD.len() - 1)..].to_vec();
        }
    }

    /// Forwards the upload's head and half its body, tells the test, and holds the connection
    /// (reading nothing more, so the client's writes back up) until the test releases it or
    /// either side goes away.
    fn stall(
        &self,
        worker: usize,
        mut client: &TcpStream,
        mut server: &TcpStream,
        closed: &AtomicBool,
        mut captured: Vec<u8>,
    ) {
        let mut buf = vec![0u8; 64 * 1024];
        let (upto, sent, length) = loop {
            if let Some(head_end) = find(&captured, b"\r\n\r\n").map(|i| i + 4) {
                let length = content_length(&captured[..head_end]).unwrap_or(0);
                let part = if length == 0 { 0 } else { (length / 2).max(1) };
                if captured.len() >= head_end + part {
                    break (head_end + part, part, length);
                }
            }
            match client.read(&mut buf) {
                Ok(0) | Err(_) => return,
                Ok(n) => captured.extend_from_slice(&buf[..n]),
            }
        };
        if server.write_all(&captured[..upto]).is_err() {
            return;
        }
        let request = String::from_utf8_lossy(&captured[..find(&captured, b"\r\n").unwrap_or(0)])
            .into_owned();
        let _ = self.stalls.lock().unwrap().send(Stall {
            worker,
            request,
            sent,
            length,
        });
        let until = Instant::now() + Duration::from_secs(30);
        while Instant::now() < until
            && !closed.load(Ordering::SeqCst)
            && !self.release.load(Ordering::SeqCst)
        {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// HTTP to the server, straight (not through the proxy).

struct Api {
    rt: tokio::runtime::Runtime,
    http: reqwest::Client,
    base: String,
}

impl Api {
    fn new(port: u16) -> Api {
        Api {
            rt: common::runtime(),
            // N.B. no pooled connections: the server behind them dies now and then.
            http: reqwest::Client::builder()
                .timeout(Duration::from_secs(20))
                .pool_max_idle_per_host(0)
                .build()
                .unwrap(),
            base: format!("http://127.0.0.1:{port}"),
        }
    }

    fn get_bytes(&self, path: &str) -> Result<Vec<u8>, String> {
        self.rt.block_on(async {
            let resp = self
                .http
                .get(format!("{}{path}", self.base))
                .bearer_auth(ADMIN)
                .send()
                .await
                .map_err(|e| format!("GET {path}: {e}"))?;
            let status = resp.status();
            let body = resp.bytes().await.map_err(|e| format!("GET {path}: {e}"))?;
            if !status.is_success() {
                return Err(format!(
                    "GET {path}: {status}: {}",
                    String::from_utf8_lossy(&body)
                ));
            }
            Ok(body.to_vec())
        })
    }

    fn get(&self, path: &str) -> Result<Value, String> {
        let body = self.get_bytes(path)?;
        serde_json::from_slice(&body).map_err(|e| format!("GET {path}: {e}"))
    }
}

// ---------------------------------------------------------------------------------------------
// The schedule.

#[derive(Debug, Clone, Copy, PartialEq)]
enum What {
    /// SIGKILL a worker (the one holding the lease, mostly).
    Worker,
    Server,
    /// Stall the next checkpoint upload, then SIGKILL the worker sending it…
    UploadWorker,
    /// … or the server receiving it.
    UploadServer,
}

#[derive(Debug, Clone, Copy)]
struct Planned {
    what: What,
    /// Not before this stage (0 = S1) runs; a kill its stage had no time for moves on.
    stage: usize,
}

/// Exactly the quotas: 10 worker kills and 4 server kills, two of them mid-upload (one of
/// each, in S1 and S2, the order by seed), at least two worker kills and a server kill in S3,
/// the rest spread by seed, S1 (the fastest stage) taking the most.
fn plan(rng: &mut ChaCha8Rng) -> VecDeque<Planned> {
    let mut uploads = [What::UploadWorker, What::UploadServer];
    uploads.shuffle(rng);
    let mut pool = [
        vec![What::Worker; MIN_WORKER_KILLS - 3],
        vec![What::Server; MIN_SERVER_KILLS - 2],
    ]
    .concat();
    pool.shuffle(rng);
    let n1 = rng.gen_range(4..=5);
    let n2 = rng.gen_range(2..=3);
    let mut stages = [
        pool[..n1].to_vec(),
        pool[n1..n1 + n2].to_vec(),
        [
            &pool[n1 + n2..],
            &[What::Worker, What::Worker, What::Server][..],
        ]
        .concat(),
    ];
    let mut out = VecDeque::new();
    for (stage, kills) in stages.iter_mut().enumerate() {
        kills.shuffle(rng);
        if stage < 2 {
            out.push_back(Planned {
                what: uploads[stage],
                stage,
            });
        }
        out.extend(kills.iter().map(|&what| Planned { what, stage }));
    }
    out
}

#[derive(Debug)]
struct Kill {
    server: bool,
    /// The worker (0 or 1) when not the server.
    worker: usize,
    stage: usize,
    /// The upload in flight, when the kill landed in one.
    upload: Option<String>,
    at: Duration,
}

/// What the test sees of the running stage between kills.
#[derive(Debug, Default, Clone, Copy)]
struct Progress {
    resume_checkpoints: usize,
    last_loss: i64,
}

// ---------------------------------------------------------------------------------------------
// The harness.

struct Chaos {
    seed: u64,
    rng: ChaCha8Rng,
    started: Instant,
    tmp: Option<tempfile::TempDir>,
    dir: PathBuf,
    data: PathBuf,
    port: u16,
    server: Option<Proc>,
    server_starts: usize,
    workers: [Option<Proc>; 2],
    worker_starts: [usize; 2],
    token: String,
    proxy: Arc<Proxy>,
    proxy_ports: [u16; 2],
    stalls: mpsc::Receiver<Stall>,
    api: Api,
    kills: Vec<Kill>,
    timeline: Vec<String>,
}

impl Drop for Chaos {
    fn drop(&mut self) {
        // Processes first (Proc kills on drop), then the directory, kept when the test failed.
        self.workers = [None, None];
        self.server = None;
        if std::thread::panicking() {
            if let Some(tmp) = self.tmp.take() {
                eprintln!(
                    "chaos (seed {}): logs and data kept in {}",
                    self.seed,
                    tmp.keep().display()
                );
            }
        }
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn tail_lines(path: &Path, n: usize) -> String {
    let text = strip_ansi(&std::fs::read_to_string(path).unwrap_or_default());
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

impl Chaos {
    fn new(seed: u64) -> Chaos {
        let tmp = tempfile::Builder::new()
            .prefix("icod-chaos-")
            .tempdir()
            .unwrap();
        let dir = tmp.path().to_path_buf();
        let port = free_port();
        let (tx, stalls) = mpsc::channel();
        let proxy = Arc::new(Proxy {
            upstream: SocketAddr::from(([127, 0, 0, 1], port)),
            armed: AtomicBool::new(false),
            release: AtomicBool::new(false),
            stalls: Mutex::new(tx),
            last_lease_call: Mutex::new([None, None]),
        });
        let proxy_ports = [proxy.listen(0), proxy.listen(1)];
        Chaos {
            seed,
            rng: ChaCha8Rng::seed_from_u64(seed),
            started: Instant::now(),
            data: dir.join("server"),
            dir,
            tmp: Some(tmp),
            port,
            server: None,
            server_starts: 0,
            workers: [None, None],
            worker_starts: [0, 0],
            token: String::new(),
            proxy,
            proxy_ports,
            stalls,
            api: Api::new(port),
            kills: Vec::new(),
            timeline: Vec::new(),
        }
    }

    fn log_path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.log"))
    }

    /// A log file to append to, with a line marking this start.
    fn log_for(&self, name: &str, start: usize) -> std::fs::File {
        let mut f = OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.log_path(name))
            .unwrap();
        writeln!(
            f,
            "==== chaos: {name} start #{start} at {:?} ====",
            self.started.elapsed()
        )
        .unwrap();
        f
    }

    fn note(&mut self, what: String) {
        let line = format!("{:>7.2}s {what}", self.started.elapsed().as_secs_f64());
        eprintln!("chaos: {line}");
        self.timeline.push(line);
    }

    /// The seed, the timeline and the end of every log: what a failure message carries.
    fn context(&self) -> String {
        let mut s = format!(
            "\n== chaos seed {} (rerun: ICOD_CHAOS_SEED={} cargo test -p icod --test chaos -- --nocapture)\n== timeline\n{}\n",
            self.seed,
            self.seed,
            self.timeline.join("\n")
        );
        for name in ["server", "w1", "w2"] {
            let _ = write!(
                s,
                "== last lines of {}\n{}\n",
                self.log_path(name).display(),
                tail_lines(&self.log_path(name), 60)
            );
        }
        s
    }

    fn fail(&self, msg: impl std::fmt::Display) -> ! {
        panic!("{msg}{}", self.context())
    }

    fn start_server(&mut self) {
        assert!(self.server.is_none());
        for _ in 0..20 {
            self.server_starts += 1;
            let log = self.log_for("server", self.server_starts);
            let child = icod()
                .args(["server", "--bind", &format!("127.0.0.1:{}", self.port)])
                .arg("--data-dir")
                .arg(&self.data)
                .args(["--lease-seconds", &LEASE_SECONDS.to_string()])
                .env("ICOD_ADMIN_TOKEN", ADMIN)
                .env("ICOD_LOG", "icod_server=info,warn")
                .stdout(Stdio::null())
                .stderr(log)
                .spawn()
                .expect("icod server starts");
            let mut server = Proc(child);
            let deadline = Instant::now() + Duration::from_secs(30);
            loop {
                if server.0.try_wait().unwrap().is_some() {
                    // E.g. the port not free yet: try again.
                    break;
                }
                if self.api.get_bytes("/healthz").is_ok() {
                    self.server = Some(server);
                    return;
                }
                if Instant::now() > deadline {
                    self.fail("the server did not answer /healthz within 30 s");
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            std::thread::sleep(Duration::from_millis(250));
        }
        self.fail(format!(
            "the server did not start on port {} in 20 tries",
            self.port
        ));
    }

    fn start_worker(&mut self, w: usize) {
        assert!(self.workers[w].is_none());
        self.worker_starts[w] += 1;
        let name = format!("w{}", w + 1);
        let log = self.log_for(&name, self.worker_starts[w]);
        let child = icod()
            .args([
                "worker",
                "--server",
                &format!("http://127.0.0.1:{}", self.proxy_ports[w]),
            ])
            .args(["--token", &self.token, "--name", &name])
            .arg("--cache")
            .arg(self.dir.join(&name))
            .env("ICOD_LOG", "icod_worker=info,warn")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("icod worker starts");
        self.workers[w] = Some(Proc(child));
    }

    /// SIGKILL and wait.
    fn kill(p: &mut Option<Proc>) {
        let mut p = p.take().expect("running");
        p.0.kill().expect("SIGKILL");
        p.0.wait().unwrap();
    }

    fn kill_worker(&mut self, w: usize, stage: usize, upload: Option<String>) {
        Self::kill(&mut self.workers[w]);
        self.proxy.release.store(true, Ordering::SeqCst);
        let at = self.started.elapsed();
        self.note(format!(
            "SIGKILL w{} in {}{}",
            w + 1,
            STAGES[stage],
            upload
                .as_deref()
                .map(|u| format!(" mid-upload: {u}"))
                .unwrap_or_default()
        ));
        self.kills.push(Kill {
            server: false,
            worker: w,
            stage,
            upload,
            at,
        });
        std::thread::sleep(Duration::from_millis(self.rng.gen_range(100..1000)));
        self.start_worker(w);
    }

    fn kill_server(&mut self, stage: usize, upload: Option<String>) {
        Self::kill(&mut self.server);
        self.proxy.release.store(true, Ordering::SeqCst);
        let at = self.started.elapsed();
        self.note(format!(
            "SIGKILL server in {}{}",
            STAGES[stage],
            upload
                .as_deref()
                .map(|u| format!(" mid-upload: {u}"))
                .unwrap_or_default()
        ));
        self.kills.push(Kill {
            server: true,
            worker: 0,
            stage,
            upload,
            at,
        });
        std::thread::sleep(Duration::from_millis(self.rng.gen_range(200..1500)));
        self.start_server();
        self.note("server back".into());
    }

    fn progress(&self, stage_id: &str) -> Option<Progress> {
        let cps = self
            .api
            .get(&format!("/api/v1/stages/{stage_id}/checkpoints"))
            .ok()?;
        let resume_checkpoints = cps
            .as_array()?
            .iter()
            .filter(|c| c["kind"] == "resume")
            .count();
        let m = self
            .api
            .get(&format!(
                "/api/v1/stages/{stage_id}/metrics?keys=loss&max_points=100000"
            ))
            .ok()?;
        let last_loss = m["series"]["loss"]["iterations"]
            .as_array()
            .and_then(|its| its.iter().filter_map(Value::as_i64).max())
            .unwrap_or(0);
        Some(Progress {
            resume_checkpoints,
            last_loss,
        })
    }

    /// A kill waits for its moment: a validation has happened in the stage (so a best exists
    /// mid-stage), and since the last kill there is a new resume checkpoint (a worker kill: the
    /// stage has moved on and has something to resume from) or at least two new iterations (a
    /// server kill: the worker has been talking to the restarted server).
    fn gates_hold(what: What, now: Progress, at_last_kill: Progress) -> bool {
        now.last_loss > EVAL_EVERY
            && match what {
                What::Worker => now.resume_checkpoints > at_last_kill.resume_checkpoints,
                What::Server => now.last_loss > at_last_kill.last_loss + 1,
                What::UploadWorker | What::UploadServer => true,
            }
    }

    fn chain(&self, id: &str) -> Option<Vec<Value>> {
        let detail = self.api.get(&format!("/api/v1/chains/{id}")).ok()?;
        detail["stages"].as_array().cloned()
    }
}

fn get_ok(c: &Chaos, path: &str) -> Value {
    c.api.get(path).unwrap_or_else(|e| c.fail(e))
}

fn iterations_of(series: &Value) -> Vec<i64> {
    series["iterations"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_i64).collect())
        .unwrap_or_default()
}

/// What is wrong with stage `k`'s `loss` series, if anything: it must hold each iteration
/// 1..=N once, and `total` must be N; until the stage is `complete`, only repeats count.
fn series_problem(c: &Chaos, k: usize, sid: &str, complete: bool) -> Option<String> {
    let m = match c.api.get(&format!(
        "/api/v1/stages/{sid}/metrics?keys=loss&max_points=100000"
    )) {
        Ok(m) => m,
        Err(e) => return Some(e),
    };
    let loss = &m["series"]["loss"];
    let its = iterations_of(loss);
    let want: Vec<i64> = (1..=ITERATIONS[k]).collect();
    if its == want && loss["total"].as_i64() == Some(ITERATIONS[k]) {
        return None;
    }
    let mut count = BTreeMap::<i64, usize>::new();
    for i in &its {
        *count.entry(*i).or_default() += 1;
    }
    let twice: Vec<_> = count
        .iter()
        .filter(|(_, &n)| n > 1)
        .map(|(i, _)| *i)
        .collect();
    let missing: Vec<_> = want.iter().filter(|i| !count.contains_key(i)).collect();
    if !complete && twice.is_empty() {
        return None;
    }
    Some(format!(
        "{}'s loss series does not hold 1..={} once each: total {}, {} points, more than once: {twice:?}, missing: {missing:?}",
        STAGES[k],
        ITERATIONS[k],
        loss["total"],
        its.len()
    ))
}

#[test]
fn the_chain_survives_seeded_kills_of_workers_and_the_server() {
    let seed = std::env::var("ICOD_CHAOS_SEED")
        .ok()
        .map(|s| {
            s.trim()
                .parse::<u64>()
                .expect("ICOD_CHAOS_SEED is an unsigned integer")
        })
        .unwrap_or(DEFAULT_SEED);
    eprintln!("chaos: seed {seed} (set ICOD_CHAOS_SEED to change it)");
    let mut c = Chaos::new(seed);
    let mut queue = plan(&mut c.rng);
    c.note(format!("plan: {queue:?}"));

    c.start_server();
    c.token = ok(
        icod()
            .args(["token", "create", "--role", "worker", "--name", "chaos"])
            .arg("--data-dir")
            .arg(&c.data)
            .output()
            .unwrap(),
        "icod token create",
    )
    .trim()
    .to_string();
    c.start_worker(0);
    c.start_worker(1);
    let spec_file = c.dir.join("chaos.toml");
    std::fs::write(&spec_file, spec()).unwrap();
    let url = format!("http://127.0.0.1:{}", c.port);
    let id = ok(
        common::run(&[
            "submit",
            spec_file.to_str().unwrap(),
            "--server",
            &url,
            "--token",
            ADMIN,
        ]),
        "icod submit",
    )
    .trim()
    .to_string();
    c.note(format!("chain {id} submitted"));

    // The stages' ids, in order.
    let stage_ids: Vec<String> = c
        .chain(&id)
        .unwrap_or_else(|| c.fail("reading the chain"))
        .iter()
        .map(|s| s["id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(stage_ids.len(), 3, "S1, S2, S3{}", c.context());

    let mut current = usize::MAX;
    let mut at_last_kill = Progress::default();
    let mut fire_at: Option<Instant> = None;
    let mut armed = false;
    loop {
        if c.started.elapsed() > CHAIN_DEADLINE {
            c.fail(format!(
                "the chain did not finish within {CHAIN_DEADLINE:?}"
            ));
        }
        // A stalled upload: the kill it was armed for, right now.
        if let Ok(stall) = c.stalls.try_recv() {
            let front = queue
                .pop_front()
                .filter(|p| matches!(p.what, What::UploadWorker | What::UploadServer));
            let Some(planned) = front else {
                c.fail(format!(
                    "an upload stalled with no kill armed for it: {stall:?}"
                ));
            };
            armed = false;
            let stage = current.min(2);
            let what = format!(
                "{} ({} of {} body bytes sent)",
                stall.request, stall.sent, stall.length
            );
            std::thread::sleep(Duration::from_millis(c.rng.gen_range(0..300)));
            if planned.what == What::UploadWorker {
                c.kill_worker(stall.worker, stage, Some(what));
            } else {
                c.kill_server(stage, Some(what));
            }
            at_last_kill = c.progress(&stage_ids[stage]).unwrap_or(at_last_kill);
            continue;
        }
        let Some(stages) = c.chain(&id) else {
            std::thread::sleep(Duration::from_millis(200));
            continue;
        };
        let statuses: Vec<&str> = stages
            .iter()
            .map(|s| s["status"].as_str().unwrap_or("?"))
            .collect();
        // N.B. a killed worker or server must cost no attempt: any failure is a finding.
        if let Some(s) = stages.iter().find(|s| {
            s["status"] == "failed"
                || s["status"] == "canceled"
                || s["failures"].as_i64() != Some(0)
        }) {
            let series: Vec<String> = (0..3)
                .filter_map(|k| series_problem(&c, k, &stage_ids[k], false))
                .collect();
            c.fail(format!(
                "stage {} is {} with {} failed attempt(s) of {}: {}\nloss series so far: {}",
                s["name"],
                s["status"],
                s["failures"],
                s["attempt"],
                s["last_error"],
                if series.is_empty() {
                    "no duplicates".to_string()
                } else {
                    series.join("; ")
                }
            ));
        }
        if statuses.iter().all(|s| *s == "succeeded") {
            c.note("chain succeeded".into());
            break;
        }
        let now_stage = statuses.iter().position(|s| *s != "succeeded").unwrap();
        if now_stage != current {
            current = now_stage;
            at_last_kill = Progress::default();
            fire_at = None;
            c.note(format!(
                "{} ({}) is next",
                STAGES[current], stages[current]["name"]
            ));
        }
        let running = statuses[current] == "running";
        let Some(next) = queue.front().copied() else {
            std::thread::sleep(Duration::from_millis(250));
            continue;
        };
        if !running || next.stage > current {
            std::thread::sleep(Duration::from_millis(200));
            continue;
        }
        match next.what {
            What::UploadWorker | What::UploadServer => {
                if !armed {
                    c.proxy.arm();
                    armed = true;
                    c.note(format!("armed the proxy for {:?}", next.what));
                }
            }
            What::Worker | What::Server => {
                let Some(now) = c.progress(&stage_ids[current]) else {
                    std::thread::sleep(Duration::from_millis(200));
                    continue;
                };
                if !Chaos::gates_hold(next.what, now, at_last_kill) {
                    fire_at = None;
                } else if fire_at.is_none() {
                    fire_at =
                        Some(Instant::now() + Duration::from_millis(c.rng.gen_range(0..2500)));
                } else if fire_at.is_some_and(|t| Instant::now() >= t) {
                    queue.pop_front();
                    fire_at = None;
                    if next.what == What::Worker {
                        // Mostly the worker holding the lease: that is where work can be lost.
                        let w = match c.proxy.busy(Duration::from_millis(2500)) {
                            Some(busy) if c.rng.gen_bool(0.8) => busy,
                            Some(busy) => 1 - busy,
                            None => c.rng.gen_range(0..2),
                        };
                        c.kill_worker(w, current, None);
                    } else {
                        c.kill_server(current, None);
                    }
                    at_last_kill = c.progress(&stage_ids[current]).unwrap_or(now);
                    continue;
                }
            }
        }
        std::thread::sleep(Duration::from_millis(150));
    }
    let chain_time = c.started.elapsed();

    // Quotas: whatever the seed, the schedule must have delivered them.
    let worker_kills = c.kills.iter().filter(|k| !k.server).count();
    let server_kills = c.kills.iter().filter(|k| k.server).count();
    let s3_kills = c.kills.iter().filter(|k| k.stage == 2).count();
    let upload_kills = c.kills.iter().filter(|k| k.upload.is_some()).count();
    let quotas = format!(
        "kills: {worker_kills} worker, {server_kills} server, {s3_kills} in S3, {upload_kills} mid-upload; not done: {queue:?}"
    );
    if worker_kills < MIN_WORKER_KILLS
        || server_kills < MIN_SERVER_KILLS
        || s3_kills < MIN_S3_KILLS
        || upload_kills < MIN_UPLOAD_KILLS
    {
        c.fail(format!(
            "the kill quotas were not met (≥ {MIN_WORKER_KILLS} worker, ≥ {MIN_SERVER_KILLS} server, ≥ {MIN_S3_KILLS} in S3, ≥ {MIN_UPLOAD_KILLS} mid-upload): {quotas}"
        ));
    }

    // Every stage's loss series: each iteration once.
    for (k, sid) in stage_ids.iter().enumerate() {
        if let Some(problem) = series_problem(&c, k, sid, true) {
            c.fail(problem);
        }
    }

    // Every blob hashes to its sha256, as served and as stored; every stage has a best.
    let mut blobs = 0;
    for (k, sid) in stage_ids.iter().enumerate() {
        let cps = get_ok(&c, &format!("/api/v1/stages/{sid}/checkpoints"));
        let cps = cps.as_array().cloned().unwrap_or_default();
        if !cps.iter().any(|cp| cp["kind"] == "best") {
            c.fail(format!(
                "{} succeeded without a best checkpoint: {cps:?}",
                STAGES[k]
            ));
        }
        for cp in &cps {
            let want = cp["sha256"].as_str().unwrap();
            let served = c
                .api
                .get_bytes(&format!(
                    "/api/v1/checkpoints/{}/blob",
                    cp["id"].as_str().unwrap()
                ))
                .unwrap_or_else(|e| c.fail(format!("downloading {cp}: {e}")));
            let stored = std::fs::read(c.data.join("blobs").join(&want[..2]).join(&want[2..]))
                .unwrap_or_else(|e| c.fail(format!("reading the stored blob of {cp}: {e}")));
            for (how, bytes) in [("served", &served), ("stored", &stored)] {
                let got = hex::encode(Sha256::digest(bytes));
                if got != want || Some(bytes.len() as i64) != cp["size"].as_i64() {
                    c.fail(format!(
                        "the {how} blob of {cp} hashes to {got} ({} bytes)",
                        bytes.len()
                    ));
                }
            }
            blobs += 1;
        }
    }

    // Every attempt starts at its resume step + 1; no kill costs more than a resume interval.
    let mut attempts = Vec::new();
    let mut redone = Vec::new();
    // Per attempt: how it ended, where it continued from and which loss iterations it ran.
    let mut history = Vec::new();
    for (k, sid) in stage_ids.iter().enumerate() {
        let leases = get_ok(&c, &format!("/api/v1/stages/{sid}/leases"));
        let leases = leases.as_array().cloned().unwrap_or_default();
        let order: Vec<i64> = leases
            .iter()
            .filter_map(|l| l["attempt"].as_i64())
            .collect();
        if order.is_empty() || order.windows(2).any(|w| w[0] >= w[1]) {
            c.fail(format!(
                "{}'s leases are not ordered by attempt: {leases:?}",
                STAGES[k]
            ));
        }
        attempts.push(leases.len());
        // (resumed from, the lease's loss iterations) per attempt.
        let mut runs: Vec<(Option<i64>, Vec<i64>)> = Vec::new();
        for lease in &leases {
            let lid = lease["id"]
                .as_str()
                .unwrap_or_else(|| c.fail(format!("a lease without an id: {lease}")));
            let resumed = lease["resumed_from"].as_i64();
            let m = get_ok(
                &c,
                &format!("/api/v1/stages/{sid}/metrics?keys=loss&lease={lid}&max_points=100000"),
            );
            let its = iterations_of(&m["series"]["loss"]);
            if let Some(&first) = its.first() {
                if first != resumed.unwrap_or(0) + 1 {
                    c.fail(format!(
                        "{} attempt {}: first loss at iteration {first}, resumed from {resumed:?}: {lease}",
                        STAGES[k], lease["attempt"]
                    ));
                }
                if its.windows(2).any(|w| w[1] != w[0] + 1) {
                    c.fail(format!(
                        "{} attempt {}: its loss iterations have gaps or repeats: {its:?}",
                        STAGES[k], lease["attempt"]
                    ));
                }
            }
            history.push(format!(
                "{}#{} {} from {} ran {}",
                STAGES[k],
                lease["attempt"],
                lease["status"].as_str().unwrap_or("?"),
                resumed.unwrap_or(0),
                match (its.first(), its.last()) {
                    (Some(a), Some(b)) => format!("{a}..={b}"),
                    _ => "nothing".into(),
                }
            ));
            runs.push((resumed, its));
        }
        for (i, pair) in runs.windows(2).enumerate() {
            let ((resumed, its), (next_resumed, _)) = (&pair[0], &pair[1]);
            let reached = its.last().copied().unwrap_or(resumed.unwrap_or(0));
            let lost = reached - next_resumed.unwrap_or(0);
            redone.push((STAGES[k], order[i + 1], lost));
            if lost > RESUME_EVERY {
                c.fail(format!(
                    "{} attempt {} redid {lost} iterations (reached {reached}, attempt {} resumed from {next_resumed:?}); at most {RESUME_EVERY} allowed",
                    STAGES[k], order[i], order[i + 1]
                ));
            }
        }
    }

    let max_redone = redone.iter().map(|r| r.2).max().unwrap_or(0);
    let redone_list: Vec<String> = redone
        .iter()
        .map(|(s, attempt, n)| format!("{s}#{attempt}:{n}"))
        .collect();
    let in_uploads: Vec<String> = c
        .kills
        .iter()
        .filter_map(|k| {
            k.upload.as_ref().map(|u| {
                format!(
                    "{} at {:.1}s: {u}",
                    if k.server {
                        "server".into()
                    } else {
                        format!("w{}", k.worker + 1)
                    },
                    k.at.as_secs_f64()
                )
            })
        })
        .collect();
    eprintln!(
        "chaos summary: seed {seed}; {quotas}; attempts per stage {attempts:?}; redone iterations per lost attempt [{}] (max {max_redone}, allowed {RESUME_EVERY}); {blobs} blobs verified; chain {:.1} s, total {:.1} s\nchaos attempts: {}\nchaos mid-upload kills: {in_uploads:#?}",
        redone_list.join(", "),
        chain_time.as_secs_f64(),
        c.started.elapsed().as_secs_f64(),
        history.join("; ")
    );
}
