//! What the tests that start the real `icod` binary as processes share: a tiny chain spec, the
//! command with a clean environment, a server on a free loopback port, workers, and waiting.
#![allow(dead_code)] // N.B. each test binary uses a different part of this module.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A two-model chain small enough to run in seconds: S1, S2 and S3 of a few iterations each.
pub const TINY: &str = r#"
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

/// TINY with a long S1 (a validation, so maybe a new best checkpoint, and a resume checkpoint
/// every 5 iterations), so a test can act mid-stage.
pub fn long_tiny(s1_iterations: usize) -> String {
    let spec = TINY.replace(
        "iterations = 3\nbatch_size = 4\neval_every = 3\neval_episodes = 6\nresume_every = 1",
        &format!(
            "iterations = {s1_iterations}\nbatch_size = 4\neval_every = 5\n\
             eval_episodes = 6\nresume_every = 5"
        ),
    );
    assert_ne!(spec, TINY, "the replaced lines are in TINY");
    spec
}

/// A child process, killed when dropped so a failing test leaves nothing running.
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `icod` without the caller's server settings.
pub fn icod() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_icod-under-test"));
    c.env_remove("ICOD_DATABASE_URL")
        .env_remove("ICOD_SERVER")
        .env_remove("ICOD_TOKEN");
    c
}

pub fn run(args: &[&str]) -> Output {
    icod().args(args).output().expect("icod runs")
}

/// The command's stdout; panics with its stderr when it failed.
pub fn ok(o: Output, what: &str) -> String {
    assert!(
        o.status.success(),
        "{what} failed: {}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

/// `icod server --bind BIND --data-dir DATA ARGS…` with `admin` as its admin token; returns it
/// once it listens, and its URL.
pub fn start_server_on(bind: &str, data: &Path, admin: &str, args: &[&str]) -> (Proc, String) {
    start_server_with_env(bind, data, admin, args, &[])
}

/// [`start_server_on`] with environment variables of the server's own (e.g. an S3 endpoint).
///
/// N.B. set here, never with `std::env::set_var`: the tests of one file run in parallel, and a
/// server spawned by one test would inherit what another had just set.
pub fn start_server_with_env(
    bind: &str,
    data: &Path,
    admin: &str,
    args: &[&str],
    env: &[(&str, &str)],
) -> (Proc, String) {
    let mut child = icod()
        .args(["server", "--bind", bind])
        .arg("--data-dir")
        .arg(data)
        .args(args)
        .envs(env.iter().copied())
        .env("ICOD_ADMIN_TOKEN", admin)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("icod server starts");
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let log_path = server_log(data);
    if let Some(parent) = log_path.parent() {
        std::fs::create_dir_all(parent).unwrap();
    }
    let mut log = std::fs::File::create(log_path).unwrap();
    let addr = loop {
        let line = lines
            .next()
            .expect("the server says where it listens")
            .unwrap();
        let _ = writeln!(log, "{line}");
        if let Some(rest) = line.split("listening on http://").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    // N.B. keep draining stderr, or the server blocks once the pipe is full.
    std::thread::spawn(move || {
        for line in lines.map_while(Result::ok) {
            let _ = writeln!(log, "{line}");
        }
    });
    (Proc(child), format!("http://{addr}"))
}

/// Where [`start_server_on`] keeps the server's log: next to its data dir, for a failing
/// test to show (see [`logs`]).
pub fn server_log(data: &Path) -> PathBuf {
    data.with_extension("server.log")
}

/// A worker token made with `icod token create` on the server's data dir.
pub fn worker_token(data: &Path) -> String {
    ok(
        icod()
            .args(["token", "create", "--role", "worker", "--name", "w"])
            .arg("--data-dir")
            .arg(data)
            .output()
            .unwrap(),
        "icod token create",
    )
    .trim()
    .to_string()
}

/// `icod worker` logging to `dir/NAME.log`; returns it and its log.
pub fn start_worker(url: &str, token: &str, name: &str, dir: &Path) -> (Proc, PathBuf) {
    start_worker_with(url, token, name, dir, &[])
}

/// [`start_worker`] with more arguments, e.g. `--label`.
pub fn start_worker_with(
    url: &str,
    token: &str,
    name: &str,
    dir: &Path,
    args: &[&str],
) -> (Proc, PathBuf) {
    let log = dir.join(format!("{name}.log"));
    let child = icod()
        .args(["worker", "--server", url, "--token", token, "--name", name])
        .args(args)
        .arg("--cache")
        .arg(dir.join(name))
        .env("ICOD_LOG", "icod_worker=info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("icod worker starts");
    (Proc(child), log)
}

/// `icod submit SPEC`'s chain id.
pub fn submit(spec: &Path, url: &str, token: &str) -> String {
    let id = ok(
        run(&[
            "submit",
            spec.to_str().unwrap(),
            "--server",
            url,
            "--token",
            token,
        ]),
        "icod submit",
    )
    .trim()
    .to_string();
    assert_eq!(id.len(), 36, "submit prints the chain id: {id:?}");
    id
}

/// `icod fetch ID --model MODEL -o OUT`: the chain's best checkpoint of that model.
pub fn fetch(url: &str, token: &str, id: &str, model: &str, out: &Path) {
    ok(
        run(&[
            "fetch",
            id,
            "--model",
            model,
            "-o",
            out.to_str().unwrap(),
            "--server",
            url,
            "--token",
            token,
        ]),
        "icod fetch",
    );
}

/// `icod chain ID` as (stage, status) rows.
pub fn stage_table(url: &str, token: &str, id: &str) -> Vec<(String, String)> {
    stage_table_of(&ok(
        run(&["chain", id, "--server", url, "--token", token]),
        "icod chain",
    ))
}

/// Waits until all `stages` of the chain succeeded; panics with the logs when one fails or
/// `within` passes.
pub fn wait_for_chain(
    url: &str,
    token: &str,
    id: &str,
    stages: usize,
    within: Duration,
    logs_of: &[&Path],
) -> Vec<(String, String)> {
    let deadline = Instant::now() + within;
    loop {
        // The server may be down for a moment (a restart test): try again.
        let out = run(&["chain", id, "--server", url, "--token", token]);
        if out.status.success() {
            let rows = stage_table_of(&String::from_utf8_lossy(&out.stdout));
            assert!(
                rows.iter().all(|(_, s)| s != "failed" && s != "canceled"),
                "a stage did not succeed: {rows:?}\n{}",
                logs(logs_of)
            );
            if rows.len() == stages && rows.iter().all(|(_, s)| s == "succeeded") {
                return rows;
            }
        }
        assert!(
            Instant::now() < deadline,
            "the chain did not finish within {within:?}\n{}",
            logs(logs_of)
        );
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn stage_table_of(out: &str) -> Vec<(String, String)> {
    // The table ends at the first blank line (placement requirements follow it).
    out.lines()
        .skip(2)
        .take_while(|l| !l.trim().is_empty())
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            Some((w.next()?.to_string(), w.next()?.to_string()))
        })
        .collect()
}

pub fn logs(files: &[&Path]) -> String {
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

/// Drops the ANSI colour codes tracing puts around field names.
pub fn strip_ansi(s: &str) -> String {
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

/// Waits for `line` in the log, at most `within`.
pub fn wait_for_log(log: &Path, line: &str, within: Duration) {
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

/// Polls `done` every 50 ms until it holds; panics with `what` and the logs after `within`.
pub fn wait_until(what: &str, within: Duration, logs_of: &[&Path], mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + within;
    while !done() {
        assert!(
            Instant::now() < deadline,
            "{what}: not within {within:?}\n{}",
            logs(logs_of)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A current-thread runtime for the typed client in tests.
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}
