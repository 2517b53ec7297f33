//! `icod bench …`: measured speed on this CPU. Numbers here are measurements, never asserted in
//! tests (these machines are noisy); set `RAYON_NUM_THREADS` to fix the thread count.

use std::path::PathBuf;

use candle::Device;
use clap::{Args, Subcommand};
use icod_distill::model::{time_steps, Agent};
use serde::Serialize;

use super::common::read_spec;
use super::profile::chain_configs;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Decision steps per second (FPS) of every model of a chain.
    Infer(InferArgs),
    /// Training iterations and episodes per second of every stage of a chain.
    Train(super::bench_train::TrainArgs),
    /// Ready → grant latency and metric ingestion of a server with simulated workers.
    Orchestrator(super::bench_orchestrator::OrchestratorArgs),
    /// Server time of the dashboard's pages with thousands of chains and many metric points.
    Dashboard(super::bench_dashboard::DashboardArgs),
}

#[derive(Debug, Args)]
pub struct InferArgs {
    /// The chain spec (TOML).
    spec: PathBuf,
    /// Episodes decided at once.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Seconds to measure each model for (after warm-up).
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Serialize)]
pub struct InferResult {
    pub model: String,
    pub batch: usize,
    pub steps: usize,
    /// Decision steps per second (each decides `batch` episodes).
    pub fps: f64,
    pub ms_per_step: f64,
    pub fps_vs_first: f64,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Infer(args) => infer(args),
        BenchCommand::Train(args) => super::bench_train::train(args),
        BenchCommand::Orchestrator(args) => super::bench_orchestrator::run(args),
        BenchCommand::Dashboard(args) => super::bench_dashboard::run(args),
    }
}

fn infer(args: InferArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.batch >= 1, "--batch must be at least 1");
    let spec = read_spec(&args.spec)?;
    let mut results: Vec<InferResult> = Vec::new();
    for (name, cfg) in chain_configs(&spec)? {
        let (agent, _vars) = Agent::build(&cfg, 0, &Device::Cpu)?;
        let (steps, elapsed) = time_steps(&agent, args.batch, args.seconds)?;
        let fps = steps as f64 / elapsed.as_secs_f64();
        let first = results.first().map_or(fps, |r| r.fps);
        results.push(InferResult {
            model: name,
            batch: args.batch,
            steps,
            fps,
            ms_per_step: 1e3 / fps,
            fps_vs_first: fps / first,
        });
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results)?);
        return Ok(());
    }
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    println!(
        "decision steps per second at batch {} (threads: {threads})",
        args.batch
    );
    println!(
        "{:<8} {:>8} {:>10} {:>10} {:>8}",
        "model", "steps", "FPS", "ms/step", "vs first"
    );
    for r in &results {
        println!(
            "{:<8} {:>8} {:>10.1} {:>10.2} {:>8.2}",
            r.model, r.steps, r.fps, r.ms_per_step, r.fps_vs_first
        );
    }
    Ok(())
}
