//! `icod demo`: the whole system on this machine, in one command. A server and N workers run
//! as child processes of this one (the same binary), the demo chain is submitted and watched,
//! and its report printed; then everything is stopped.
//!
//! What it says goes to stdout, so `icod demo >log` keeps the whole story (without a terminal,
//! a few lines per stage: see `watch`); warnings and errors go to stderr.
//!
//! Everything lives in one data directory (the server's database and blobs, the tokens, each
//! worker's cache, the logs), so running the command again finds its chain: one still running
//! is watched again (its stages resume from their last resume checkpoints), one finished is
//! reported without training anything.

use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, TcpListener};
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Args;
use icod_api::spec::ChainSpec;
use icod_api::status::ChainStatus;
use icod_api::views::ChainDetail;
use icod_server::store::tokens::Role;
use icod_server::store::Store;
use icod_worker::Client;
use rand::RngCore;

use super::common::{absolute, data_dir, read_spec};
use super::remote_report::{self, Format};
use super::watch::{self, Ending};

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Worker processes to start.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// The chain to run.
    #[arg(long, default_value = "configs/demo.toml")]
    spec: PathBuf,
    /// Where the demo keeps its state (default: the user's data directory, `icod/demo` in it).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// The port to serve on when it is free (else any free port).
    #[arg(long, default_value_t = 8737)]
    port: u16,
}

/// Exit code after Ctrl-C (128 + SIGINT, as shells report it).
const EXIT_INTERRUPTED: i32 = 130;

/// How long a worker may take to upload its resume checkpoint and exit after SIGTERM.
const WORKER_DRAIN: Duration = Duration::from_secs(60);
const SERVER_DRAIN: Duration = Duration::from_secs(15);

/// Where the demo keeps its state: `--data-dir` made absolute, else `demo/` in icod's data
/// directory ([`data_dir`]: `$XDG_DATA_HOME/icod/demo`, else `~/.local/share/icod/demo`).
pub fn demo_dir(given: Option<&Path>) -> anyhow::Result<PathBuf> {
    match given {
        Some(dir) => absolute(dir),
        None => Ok(data_dir()?.join("demo")),
    }
}

/// A child process: SIGTERM and a wait on [`Proc::stop`]; killed if dropped still running
/// (an error path), so the demo never leaves processes behind.
struct Proc {
    name: String,
    child: Child,
}

impl Proc {
    /// Sends SIGTERM (the worker drains, the server shuts down gracefully).
    ///
    /// N.B. through kill(1): std has no portable way to send a signal other than SIGKILL.
    fn terminate(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = Command::new("kill")
                .args(["-TERM", &self.child.id().to_string()])
                .status();
        }
    }

    /// Waits up to `within` for the exit, then kills.
    fn wait(&mut self, within: Duration) {
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if !matches!(self.child.try_wait(), Ok(None)) {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        eprintln!("{} did not exit in {within:?}; killing it", self.name);
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn icod_command() -> anyhow::Result<Command> {
    let exe = std::env::current_exe().context("finding this program's path")?;
    let mut c = Command::new(exe);
    // N.B. a process group of its own: Ctrl-C in the terminal reaches only this process,
    // which then stops the children in order (workers first, so they can still upload).
    c.process_group(0);
    Ok(c)
}

/// Reads a secret kept in the data dir, or creates it with `make` (owner-readable only).
async fn kept_secret<F, Fut>(file: &Path, make: F) -> anyhow::Result<String>
where
    F: FnOnce() -> Fut,
    Fut: std::future::Future<Output = anyhow::Result<String>>,
{
    if let Ok(s) = std::fs::read_to_string(file) {
        let s = s.trim().to_string();
        if !s.is_empty() {
            return Ok(s);
        }
    }
    let secret = make().await?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .truncate(true)
        .mode(0o600)
        .open(file)
        .with_context(|| format!("writing {}", file.display()))?;
    std::io::Write::write_all(&mut f, secret.as_bytes())?;
    Ok(secret)
}

fn random_secret() -> String {
    let mut bytes = [0u8; 24];
    rand::thread_rng().fill_bytes(&mut bytes);
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    format!("icod-demo-{hex}")
}

fn port_is_free(port: u16) -> bool {
    TcpListener::bind(SocketAddr::from(([127, 0, 0, 1], port))).is_ok()
}

/// Starts `icod server`; returns it once it listens, with its URL. Its log goes to `log`.
fn start_server(dir: &Path, port: u16, admin: &str, log: &Path) -> anyhow::Result<(Proc, String)> {
    let bind = format!("127.0.0.1:{port}");
    let mut child = icod_command()?
        .args(["server", "--bind", &bind, "--open-dashboard"])
        .arg("--data-dir")
        .arg(dir)
        .env("ICOD_ADMIN_TOKEN", admin)
        .env_remove("ICOD_DATABASE_URL")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting icod server")?;
    let stderr = child.stderr.take().context("the server's stderr")?;
    let mut proc = Proc {
        name: "the server".into(),
        child,
    };
    let mut out = std::fs::File::create(log).with_context(|| format!("{}", log.display()))?;
    let mut lines = BufReader::new(stderr).lines();
    let addr = loop {
        let Some(line) = lines.next() else {
            proc.wait(Duration::from_secs(1));
            bail!("icod server exited before listening; see {}", log.display());
        };
        let line = line?;
        std::io::Write::write_all(&mut out, format!("{line}\n").as_bytes())?;
        if let Some(rest) = line.split("listening on http://").nth(1) {
            break rest
                .split_whitespace()
                .next()
                .context("the server's address")?
                .to_string();
        }
    };
    // N.B. keep draining its stderr into the log, or the server blocks once the pipe is full.
    std::thread::spawn(move || {
        for line in lines.map_while(Result::ok) {
            let _ = std::io::Write::write_all(&mut out, format!("{line}\n").as_bytes());
        }
    });
    Ok((proc, format!("http://{addr}")))
}

fn start_worker(url: &str, token: &str, name: &str, dir: &Path) -> anyhow::Result<Proc> {
    let log = dir.join("logs").join(format!("{name}.log"));
    let child = icod_command()?
        .args(["worker", "--server", url, "--name", name])
        .arg("--cache")
        .arg(dir.join("workers").join(name))
        .env("ICOD_TOKEN", token)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).with_context(|| format!("{}", log.display()))?)
        .spawn()
        .with_context(|| format!("starting worker {name}"))?;
    Ok(Proc {
        name: format!("worker {name}"),
        child,
    })
}

/// The newest chain of `spec` on the server, if any.
async fn chain_of(client: &Client, spec: &ChainSpec) -> anyhow::Result<Option<ChainDetail>> {
    for c in client.chains(200).await? {
        let detail = client.chain(&c.id).await?;
        let same =
            serde_json::from_value::<ChainSpec>(detail.spec.clone()).is_ok_and(|s| &s == spec);
        if same {
            return Ok(Some(detail));
        }
    }
    Ok(None)
}

/// How the watch ended: the chain ended, or Ctrl-C stopped it.
enum Outcome {
    Ended(Ending),
    Interrupted,
}

pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.workers >= 1, "--workers must be at least 1");
    let spec = read_spec(&args.spec)?;
    let dir = demo_dir(args.data_dir.as_deref())?;
    for sub in ["server", "logs", "workers"] {
        std::fs::create_dir_all(dir.join(sub))
            .with_context(|| format!("creating {}", dir.join(sub).display()))?;
    }
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let admin = runtime.block_on(kept_secret(&dir.join("admin-token"), || async {
        Ok(random_secret())
    }))?;
    let log = dir.join("logs/server.log");
    let port = if port_is_free(args.port) {
        args.port
    } else {
        0
    };
    // N.B. the port may have been taken between the check and the server's bind: then any.
    let (mut server, url) = match start_server(&dir.join("server"), port, &admin, &log) {
        Ok(s) => s,
        Err(_) if port != 0 => start_server(&dir.join("server"), 0, &admin, &log)?,
        Err(e) => return Err(e),
    };
    println!(
        "icod demo: data in {}; dashboard at {url}/ (open to read; log in with the token in \
         admin-token there to cancel or retry); logs in {}",
        dir.display(),
        dir.join("logs").display()
    );
    let client = Client::new(&url, &admin)?;
    let mut workers: Vec<Proc> = Vec::new();
    let result = runtime.block_on(async {
        let existing = chain_of(&client, &spec).await?;
        let chain = match existing {
            Some(c) if c.chain.status == ChainStatus::Succeeded => {
                println!(
                    "chain {} of this spec has already finished: its report follows",
                    c.chain.id
                );
                c
            }
            Some(c) if !c.chain.status.is_final() => {
                println!(
                    "resuming chain {} ({}): run again, it resumes",
                    c.chain.id, c.chain.status
                );
                if c.chain.status == ChainStatus::Paused {
                    client.resume(&c.chain.id).await?;
                }
                c
            }
            _ => {
                let c = client.submit(&spec).await?;
                println!("submitted chain {} ({} stages)", c.chain.id, c.stages.len());
                c
            }
        };
        println!("dashboard: {url}/chains/{}", chain.chain.id);
        if chain.chain.status != ChainStatus::Succeeded {
            let db = icod_server::Config {
                data_dir: dir.join("server"),
                ..icod_server::Config::default()
            }
            .database_url();
            let worker_token = kept_secret(&dir.join("worker-token"), || async {
                let store = Store::open(&db)
                    .await
                    .with_context(|| format!("opening {db}"))?;
                Ok(store
                    .create_token("icod demo workers", Role::Worker)
                    .await?
                    .token)
            })
            .await?;
            for i in 1..=args.workers {
                workers.push(start_worker(
                    &url,
                    &worker_token,
                    &format!("demo-w{i}"),
                    &dir,
                )?);
            }
            println!(
                "started {} workers; Ctrl-C stops everything (run again to resume)",
                args.workers
            );
        }
        // SIGTERM too: the children have process groups of their own, so a demo killed
        // without stopping them would leave them running.
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .context("listening for SIGTERM")?;
        let outcome = tokio::select! {
            end = watch::watch(&client, &chain.chain.id, watch::Out::Stdout) => Outcome::Ended(end?),
            _ = tokio::signal::ctrl_c() => Outcome::Interrupted,
            _ = term.recv() => Outcome::Interrupted,
        };
        if let Outcome::Ended(_) = &outcome {
            let report = match client.chain_report(&chain.chain.id).await {
                Ok(c) => remote_report::build(&c),
                Err(e) => Err(e.into()),
            };
            match report {
                Ok(r) => remote_report::print(&r, Format::Md)?,
                Err(e) => eprintln!("no report: {e:#}"),
            }
        }
        anyhow::Ok(outcome)
    });
    // Workers first: they upload a resume checkpoint while the server still takes it.
    for w in &mut workers {
        w.terminate();
    }
    for w in &mut workers {
        w.wait(WORKER_DRAIN);
    }
    server.terminate();
    server.wait(SERVER_DRAIN);
    match result? {
        Outcome::Ended(end) => {
            if end.exit_code() != 0 {
                eprintln!(
                    "the chain did not succeed: see `icod chain` and the logs in {}",
                    dir.join("logs").display()
                );
            }
            std::process::exit(end.exit_code())
        }
        Outcome::Interrupted => {
            println!("stopped; run the same command again to resume");
            std::process::exit(EXIT_INTERRUPTED)
        }
    }
}
