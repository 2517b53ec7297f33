//! The whole system as a lab runs it: `icod server`, two `icod worker` processes and the client
//! commands, all the real binary on loopback.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use icod_api::spec::{ChainSpec, StageKind};
use icod_api::stage::StageConfig;

const ADMIN: &str = "e2e-worker-test-admin";

const TINY: &str = r#"
name = "tiny"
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
iterations = 3
batch_size = 4
eval_every = 3
eval_episodes = 6
resume_every = 1
seed = 2

[s2]
iterations = 2
batch_size = 4
eval_every = 2
eval_episodes = 6
resume_every = 1
teacher_forcing_only = 1

[s3]
iterations = 1
batch_size = 4
lr = 1e-4
eval_episodes = 6
resume_every = 1
"#;

/// A child process, killed when dropped so a failing test leaves nothing running.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn icod() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_icod"));
    c.env_remove("ICOD_DATABASE_URL")
        .env_remove("ICOD_SERVER")
        .env_remove("ICOD_TOKEN");
    c
}

fn run(args: &[&str]) -> Output {
    icod().args(args).output().expect("icod runs")
}

fn ok(o: Output, what: &str) -> String {
    assert!(
        o.status.success(),
        "{what} failed: {}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

/// `icod server` on a free loopback port; returns it and its URL.
fn start_server(data: &Path) -> (Proc, String) {
    let mut child = icod()
        .args(["server", "--bind", "127.0.0.1:0", "--lease-seconds", "6"])
        .arg("--data-dir")
        .arg(data)
        .env("ICOD_ADMIN_TOKEN", ADMIN)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("icod server starts");
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let addr = loop {
        let line = lines
            .next()
            .expect("the server says where it listens")
            .unwrap();
        if let Some(rest) = line.split("listening on http://").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    // N.B. keep draining stderr, or the server blocks once the pipe is full.
    std::thread::spawn(move || for _ in lines {});
    (Proc(child), format!("http://{addr}"))
}

fn start_worker(url: &str, token: &str, name: &str, dir: &Path) -> (Proc, PathBuf) {
    let log = dir.join(format!("{name}.log"));
    let child = icod()
        .args(["worker", "--server", url, "--token", token, "--name", name])
        .arg("--cache")
        .arg(dir.join(name))
        .env("ICOD_LOG", "icod_worker=info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("icod worker starts");
    (Proc(child), log)
}

/// `icod chain ID` as (stage, status) rows.
fn stage_table(url: &str, id: &str) -> Vec<(String, String)> {
    let out = ok(
        run(&["chain", id, "--server", url, "--token", ADMIN]),
        "icod chain",
    );
    out.lines()
        .skip(2)
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            Some((w.next()?.to_string(), w.next()?.to_string()))
        })
        .collect()
}

fn logs(files: &[&Path]) -> String {
    files
        .iter()
        .map(|f| {
            format!(
                "--- {}\n{}",
                f.display(),
                std::fs::read_to_string(f).unwrap_or_default()
            )
        })
        .collect()
}

#[test]
fn two_workers_run_a_tiny_chain_and_the_student_can_be_fetched_and_evaluated() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server(&data);
    let worker_token = ok(
        icod()
            .args(["token", "create", "--role", "worker", "--name", "w"])
            .arg("--data-dir")
            .arg(&data)
            .output()
            .unwrap(),
        "icod token create",
    )
    .trim()
    .to_string();
    let (_w1, log1) = start_worker(&url, &worker_token, "w1", tmp.path());
    let (_w2, log2) = start_worker(&url, &worker_token, "w2", tmp.path());

    let spec_file = tmp.path().join("tiny.toml");
    std::fs::write(&spec_file, TINY).unwrap();
    let id = ok(
        run(&[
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
    assert_eq!(id.len(), 36, "submit prints the chain id: {id:?}");

    let deadline = Instant::now() + Duration::from_secs(180);
    let rows = loop {
        let rows = stage_table(&url, &id);
        assert!(
            rows.iter().all(|(_, s)| s != "failed" && s != "canceled"),
            "a stage did not succeed: {rows:?}\n{}",
            logs(&[&log1, &log2])
        );
        if rows.len() == 3 && rows.iter().all(|(_, s)| s == "succeeded") {
            break rows;
        }
        assert!(
            Instant::now() < deadline,
            "the chain did not finish in time: {rows:?}\n{}",
            logs(&[&log1, &log2])
        );
        std::thread::sleep(Duration::from_millis(500));
    };
    let names: Vec<&str> = rows.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["s1:L", "s2:L>S", "s3:L<>S"]);

    let listed = ok(
        run(&["chains", "--server", &url, "--token", ADMIN]),
        "icod chains",
    );
    assert!(listed.contains(&id), "{listed}");

    // The server's refusals are shown as its message, with exit code 2.
    let missing = run(&[
        "chain",
        "00000000-0000-7000-8000-000000000000",
        "--server",
        &url,
        "--token",
        ADMIN,
    ]);
    assert_eq!(missing.status.code(), Some(2));
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(err.contains("no chain with id"), "{err}");
    let forbidden = run(&[
        "submit",
        spec_file.to_str().unwrap(),
        "--server",
        &url,
        "--token",
        &worker_token,
    ]);
    assert_eq!(forbidden.status.code(), Some(2));
    let err = String::from_utf8_lossy(&forbidden.stderr);
    assert!(err.contains("admin"), "{err}");

    let student = tmp.path().join("S.safetensors");
    ok(
        run(&[
            "fetch",
            &id,
            "--model",
            "S",
            "-o",
            student.to_str().unwrap(),
            "--server",
            &url,
            "--token",
            ADMIN,
        ]),
        "icod fetch",
    );
    let eval = ok(
        icod()
            .args(["eval", "checkpoint", "--split", "val_unseen", "--json"])
            .arg("--checkpoint")
            .arg(&student)
            .arg("--dataset")
            .arg(&spec_file)
            .env("ICOD_CACHE", tmp.path().join("eval-cache"))
            .output()
            .unwrap(),
        "icod eval checkpoint",
    );
    let summary: serde_json::Value = serde_json::from_str(eval.trim()).unwrap();
    assert!(summary["sr"].as_f64().is_some(), "{summary}");

    // The config the server stored per stage is what `icod_api::stage::StageConfig` reads, and
    // it carries the spec's settings for the stage's kind.
    let spec = ChainSpec::from_toml(TINY).unwrap();
    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let detail = rt.block_on(client.chain(&id)).unwrap();
    for stage in &detail.stages {
        let config: StageConfig = serde_json::from_value(stage.config.clone())
            .unwrap_or_else(|e| panic!("{}: {e}\n{}", stage.name, stage.config));
        let kind = match stage.kind.as_str() {
            "s1" => StageKind::S1,
            "s2" => StageKind::S2,
            "s3" => StageKind::S3,
            other => panic!("unexpected kind {other}"),
        };
        assert_eq!(&config.settings, spec.settings(kind), "{}", stage.name);
        assert_eq!(config.dataset, spec.dataset);
        assert_eq!(config.teacher, spec.models[&stage.teacher]);
        assert_eq!(config.kd.is_some(), kind != StageKind::S1);
    }
}

/// Drops the ANSI colour codes tracing puts around field names.
fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\x1b' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

#[test]
fn a_stage_whose_worker_is_killed_resumes_on_another_worker() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server(&data);
    let token = ok(
        icod()
            .args(["token", "create", "--role", "worker", "--name", "w"])
            .arg("--data-dir")
            .arg(&data)
            .output()
            .unwrap(),
        "icod token create",
    )
    .trim()
    .to_string();
    // A long S1 with a resume checkpoint every few iterations, so the kill lands mid-stage.
    let spec = TINY.replace(
        "iterations = 3\nbatch_size = 4\neval_every = 3\neval_episodes = 6\nresume_every = 1",
        "iterations = 60\nbatch_size = 4\neval_every = 60\neval_episodes = 6\nresume_every = 5",
    );
    assert_ne!(spec, TINY);
    let spec_file = tmp.path().join("long.toml");
    std::fs::write(&spec_file, &spec).unwrap();
    let (mut w1, log1) = start_worker(&url, &token, "w1", tmp.path());
    let id = ok(
        run(&[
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

    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let s1 = rt.block_on(client.chain(&id)).unwrap().stages[0].id.clone();
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let cps = rt.block_on(client.stage_checkpoints(&s1)).unwrap();
        if cps.iter().any(|c| c.kind == "resume") {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no resume checkpoint\n{}",
            logs(&[&log1])
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // SIGKILL: no chance to report anything.
    w1.0.kill().unwrap();
    w1.0.wait().unwrap();
    let (_w2, log2) = start_worker(&url, &token, "w2", tmp.path());

    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let rows = stage_table(&url, &id);
        assert!(
            rows.iter().all(|(_, s)| s != "failed" && s != "canceled"),
            "{rows:?}\n{}",
            logs(&[&log1, &log2])
        );
        if rows.len() == 3 && rows.iter().all(|(_, s)| s == "succeeded") {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the chain did not finish in time: {rows:?}\n{}",
            logs(&[&log1, &log2])
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    let detail = rt.block_on(client.chain(&id)).unwrap();
    assert!(
        detail.stages[0].attempt >= 2,
        "S1 ended before the kill: {:?}",
        detail.stages[0]
    );
    assert_eq!(
        detail.stages[0].failures, 0,
        "a lost worker uses up no attempt"
    );
    // w2's first lease is the interrupted S1: it must have continued, not started over.
    let log = strip_ansi(&std::fs::read_to_string(&log2).unwrap());
    assert!(log.contains("resuming from a checkpoint"), "{log}");
    let first: usize = log
        .lines()
        .find(|l| l.contains("first metrics of this lease"))
        .and_then(|l| l.split("first_iteration=").nth(1))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no first iteration in w2's log:\n{log}"));
    assert!(first > 0, "w2 started S1 over: {log}");
}

/// Starts a server, one worker and the long chain; returns once the worker has uploaded a
/// resume checkpoint of S1 (so it is mid-stage).
struct Running {
    _tmp: tempfile::TempDir,
    _server: Proc,
    url: String,
    worker: Proc,
    log: PathBuf,
    id: String,
    s1: String,
    client: icod_worker::Client,
    rt: tokio::runtime::Runtime,
}

fn start_long_chain() -> Running {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (server, url) = start_server(&data);
    let token = ok(
        icod()
            .args(["token", "create", "--role", "worker", "--name", "w"])
            .arg("--data-dir")
            .arg(&data)
            .output()
            .unwrap(),
        "icod token create",
    )
    .trim()
    .to_string();
    let spec = TINY.replace(
        "iterations = 3\nbatch_size = 4\neval_every = 3\neval_episodes = 6\nresume_every = 1",
        "iterations = 400\nbatch_size = 4\neval_every = 400\neval_episodes = 6\nresume_every = 5",
    );
    let spec_file = tmp.path().join("long.toml");
    std::fs::write(&spec_file, &spec).unwrap();
    let (worker, log) = start_worker(&url, &token, "w1", tmp.path());
    let id = ok(
        run(&[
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
    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let s1 = rt.block_on(client.chain(&id)).unwrap().stages[0].id.clone();
    let deadline = Instant::now() + Duration::from_secs(120);
    while !rt
        .block_on(client.stage_checkpoints(&s1))
        .unwrap()
        .iter()
        .any(|c| c.kind == "resume")
    {
        assert!(
            Instant::now() < deadline,
            "no resume checkpoint\n{}",
            logs(&[&log])
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    Running {
        _tmp: tmp,
        _server: server,
        url,
        worker,
        log,
        id,
        s1,
        client,
        rt,
    }
}

/// Waits for `line` in the log, at most `within`.
fn wait_for_log(log: &Path, line: &str, within: Duration) {
    let deadline = Instant::now() + within;
    loop {
        let text = strip_ansi(&std::fs::read_to_string(log).unwrap_or_default());
        if text.contains(line) {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{line:?} not logged within {within:?}:\n{text}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn cancel_stops_the_running_worker_within_a_heartbeat() {
    let r = start_long_chain();
    let out = ok(
        run(&["cancel", &r.id, "--server", &r.url, "--token", ADMIN]),
        "icod cancel",
    );
    assert!(out.contains("canceled"), "{out}");
    // Lease 6 s → a heartbeat every 2 s; one more iteration to notice.
    wait_for_log(
        &r.log,
        "stage stopped: the lease has ended",
        Duration::from_secs(4),
    );
    let rows = stage_table(&r.url, &r.id);
    assert!(rows.iter().all(|(_, s)| s == "canceled"), "{rows:?}");
}

#[test]
fn sigterm_uploads_a_resume_checkpoint_and_exits() {
    let mut r = start_long_chain();
    let before =
        r.rt.block_on(r.client.stage_checkpoints(&r.s1))
            .unwrap()
            .len();
    let pid = r.worker.0.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let deadline = Instant::now() + Duration::from_secs(15);
    let status = loop {
        if let Some(s) = r.worker.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "the worker did not exit\n{}",
            logs(&[&r.log])
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status}\n{}", logs(&[&r.log]));
    let log = strip_ansi(&std::fs::read_to_string(&r.log).unwrap());
    assert!(log.contains("shutting down"), "{log}");
    let signaled = log.find("stopping: finishing the current upload").unwrap();
    let uploaded = log.rfind("resume checkpoint uploaded").unwrap();
    assert!(
        signaled < uploaded,
        "nothing uploaded after the signal:\n{log}"
    );
    // The stop wrote one more resume checkpoint, uploaded before the exit.
    let after = r.rt.block_on(r.client.stage_checkpoints(&r.s1)).unwrap();
    assert!(after.len() > before, "{before} → {}\n{log}", after.len());
    assert!(after.iter().all(|c| c.kind == "resume"));
}
