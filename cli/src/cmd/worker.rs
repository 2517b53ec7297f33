//! `icod worker`: leases stages from a server and trains them here (see `icod_worker`).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use icod_worker::{run_worker, WorkerOptions};
use tokio_util::sync::CancellationToken;

#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// The server's URL, e.g. http://10.0.0.5:8080.
    #[arg(long, env = "ICOD_SERVER")]
    server: String,
    /// A worker token (`icod token create --role worker`).
    #[arg(long, env = "ICOD_TOKEN", hide_env_values = true)]
    token: String,
    /// The name the server shows for this worker (default: the host name).
    #[arg(long)]
    name: Option<String>,
    /// Threads for tensor ops (one is fastest for the tiny models).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Where R2R datasets named by relative paths in a spec live.
    #[arg(long, default_value = ".")]
    data_root: PathBuf,
    /// Downloaded checkpoints, generated datasets and scratch space (default: the user's
    /// cache directory, `worker/` in it).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Run one stage, then exit.
    #[arg(long)]
    once: bool,
    /// A placement label this worker offers, KEY=VALUE or a bare KEY (repeatable): a spec's
    /// `[placement]` can require it (`models.L = { label = "big" }`, `s1 = { rack = "b" }`).
    /// Cores and memory are registered without labels.
    #[arg(long = "label", value_name = "KEY[=VALUE]", value_parser = parse_label)]
    labels: Vec<(String, String)>,
}

fn parse_label(arg: &str) -> Result<(String, String), String> {
    icod_api::placement::parse_label(arg).map_err(|e| e.to_string())
}

fn host_name() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "worker".into())
}

pub fn run(args: WorkerArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.threads >= 1, "--threads must be at least 1");
    // N.B. before any candle op: its thread pool reads this on first use.
    std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string());
    let opts = WorkerOptions {
        server: args.server,
        token: args.token,
        name: args.name.unwrap_or_else(host_name),
        cache: match args.cache {
            Some(dir) => super::common::absolute(&dir)?,
            None => super::common::cache_dir()?.join("worker"),
        },
        data_root: args.data_root,
        once: args.once,
        poll_wait: Duration::from_secs(20),
        labels: args.labels.into_iter().collect(),
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async move {
        let shutdown = CancellationToken::new();
        let s = shutdown.clone();
        tokio::spawn(async move {
            let mut term =
                match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                    Ok(t) => t,
                    Err(e) => {
                        tracing::error!(error = %e, "cannot listen for SIGTERM");
                        return;
                    }
                };
            tokio::select! {
                _ = term.recv() => {}
                _ = tokio::signal::ctrl_c() => {}
            }
            eprintln!("stopping: finishing the current upload");
            s.cancel();
        });
        run_worker(opts, shutdown).await?;
        anyhow::Ok(())
    })
}
