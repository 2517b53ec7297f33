//! `icod bench …`: measured speed on this CPU. Numbers here are measurements, never asserted in
//! tests (these machines are noisy); set `RAYON_NUM_THREADS` to fix the thread count.

use std::path::PathBuf;

use candle::Device;
use clap::{Args, Subcommand};
use icod_distill::model::{decision_flops, measured_shape, sgemm_gflops_per_s, time_steps, Agent};
use serde::Serialize;

use super::common::read_spec;
use super::profile::chain_configs;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Decision steps per second (FPS) of every model of a chain.
    Infer(InferArgs),
    /// Training iterations and episodes per second of every stage of a chain.
    Train(super::bench_train::TrainArgs),
    /// One training iteration (forward, loss, backward, AdamW) of a preset on a fixed
    /// synthetic walk: ms per iteration, GFLOP/s and the share of this CPU's sgemm rate.
    Step(StepArgs),
    /// Ready → grant latency and metric ingestion of a server with simulated workers.
    Orchestrator(super::bench_orchestrator::OrchestratorArgs),
    /// Server time of the dashboard's pages with thousands of chains and many metric points.
    Dashboard(super::bench_dashboard::DashboardArgs),
    /// What one chain submission costs through the API with many chains stored.
    Submit(super::bench_submit::SubmitArgs),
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
    /// Threads in all (default: RAYON_NUM_THREADS if set, else every core). Each shard's tensor
    /// operations get `threads / shards` of them (RAYON_NUM_THREADS).
    #[arg(long)]
    threads: Option<usize>,
    /// Parts of the batch decided on their own threads at every step, as validation decides
    /// its batches (default: one per thread, as far as the batch allows).
    #[arg(long)]
    shards: Option<usize>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct StepArgs {
    /// A model preset (`tiny-l` … `tiny-s`, `paper-l` … `paper-s`).
    #[arg(long)]
    preset: String,
    /// Episodes per iteration.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Decisions per episode.
    #[arg(long, default_value_t = 6)]
    decisions: usize,
    /// Threads in all (default: RAYON_NUM_THREADS if set, else every core). Each shard's tensor
    /// operations get `threads / shards` of them (RAYON_NUM_THREADS).
    #[arg(long)]
    threads: Option<usize>,
    /// Parts of the batch rolled out and back-propagated on their own threads, the gradients
    /// summed (S1's `shards`; default: one per thread, as far as the batch allows).
    #[arg(long)]
    shards: Option<usize>,
    /// Seconds to measure for (after one warm-up iteration; at least 3 iterations).
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// The layers' kernels: icod's fused ones, or candle's composed ops as icod used before
    /// them (to compare the two in one run).
    #[arg(long, value_enum, default_value_t = KernelsArg::Fused)]
    kernels: KernelsArg,
    /// Instead of timing, write into DIR what `scripts/pytorch_twin.py DIR` checks its PyTorch
    /// twin of this iteration against (weights, the fixed walk, loss and gradients).
    #[arg(long, value_name = "DIR")]
    write_twin: Option<std::path::PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum KernelsArg {
    Fused,
    Candle,
}

impl From<KernelsArg> for icod_distill::model::fused::Kernels {
    fn from(k: KernelsArg) -> Self {
        match k {
            KernelsArg::Fused => Self::Fused,
            KernelsArg::Candle => Self::Candle,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct InferResult {
    pub model: String,
    pub batch: usize,
    pub threads: usize,
    pub shards: usize,
    pub steps: usize,
    /// Decision steps per second (each decides `batch` episodes).
    pub fps: f64,
    pub ms_per_step: f64,
    pub fps_vs_first: f64,
    /// Analytic GFLOPs of one decision step as icod runs it (the instruction's encoding, done
    /// once per episode, not counted).
    pub gflops_per_step: f64,
    /// `gflops_per_step × fps`.
    pub achieved_gflops_per_s: f64,
    /// This machine's sgemm rate through candle (n = 2048), measured once in the same run
    /// (as many products at once as there are shards).
    pub sgemm_gflops_per_s: f64,
    /// `achieved / sgemm`.
    pub share_of_sgemm: f64,
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Infer(args) => infer(args),
        BenchCommand::Train(args) => super::bench_train::train(args),
        BenchCommand::Step(args) => step(args),
        BenchCommand::Orchestrator(args) => super::bench_orchestrator::run(args),
        BenchCommand::Dashboard(args) => super::bench_dashboard::run(args),
        BenchCommand::Submit(args) => super::bench_submit::run(args),
    }
}

/// `--threads` and `--shards` of `bench infer` and `bench step`, checked against the batch,
/// with each shard's share of the threads set for candle (RAYON_NUM_THREADS). Call it before
/// the first tensor operation: candle's thread pool is sized once.
fn threads_and_shards(
    threads: Option<usize>,
    shards: Option<usize>,
    batch: usize,
) -> anyhow::Result<(usize, usize)> {
    if threads == Some(0) || shards == Some(0) {
        anyhow::bail!("--threads and --shards must be at least 1");
    }
    let threads = threads.unwrap_or_else(candle::utils::get_num_threads);
    let shards = shards.unwrap_or(threads.min(batch));
    if shards > batch {
        anyhow::bail!("--shards: {shards} is more than the batch ({batch})");
    }
    if !threads.is_multiple_of(shards) {
        anyhow::bail!("--threads ({threads}) must be a multiple of --shards ({shards})");
    }
    std::env::set_var("RAYON_NUM_THREADS", (threads / shards).to_string());
    Ok((threads, shards))
}

fn infer(args: InferArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.batch >= 1, "--batch must be at least 1");
    let spec = read_spec(&args.spec)?;
    let (threads, shards) = threads_and_shards(args.threads, args.shards, args.batch)?;
    let sgemm = sgemm_gflops_per_s(2048, shards)?;
    let mut results: Vec<InferResult> = Vec::new();
    for (name, cfg) in chain_configs(&spec)? {
        let (agent, _vars) = Agent::build(&cfg, 0, &Device::Cpu)?;
        let (steps, elapsed) = time_steps(&agent, args.batch, shards, args.seconds)?;
        let fps = steps as f64 / elapsed.as_secs_f64();
        let first = results.first().map_or(fps, |r| r.fps);
        let gflops = decision_flops(&cfg, measured_shape(&cfg, args.batch)) as f64 / 1e9;
        let achieved = gflops * fps;
        results.push(InferResult {
            model: name,
            batch: args.batch,
            threads,
            shards,
            steps,
            fps,
            ms_per_step: 1e3 / fps,
            fps_vs_first: fps / first,
            gflops_per_step: gflops,
            achieved_gflops_per_s: achieved,
            sgemm_gflops_per_s: sgemm,
            share_of_sgemm: achieved / sgemm,
        });
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results)?);
        return Ok(());
    }
    println!(
        "decision steps per second at batch {} (threads: {threads}, shards: {shards}; this \
         CPU's sgemm: {sgemm:.1} GFLOP/s at n = 2048)",
        args.batch
    );
    println!(
        "{:<8} {:>8} {:>10} {:>10} {:>8} {:>9} {:>8}",
        "model", "steps", "FPS", "ms/step", "vs first", "GFLOP/s", "% sgemm"
    );
    for r in &results {
        println!(
            "{:<8} {:>8} {:>10.1} {:>10.2} {:>8.2} {:>9.1} {:>8.1}",
            r.model,
            r.steps,
            r.fps,
            r.ms_per_step,
            r.fps_vs_first,
            r.achieved_gflops_per_s,
            100.0 * r.share_of_sgemm
        );
    }
    Ok(())
}

fn step(args: StepArgs) -> anyhow::Result<()> {
    use icod_distill::model::AgentConfig;
    let Some(cfg) = AgentConfig::preset(&args.preset) else {
        anyhow::bail!(
            "--preset: no preset {:?}; the presets are {}",
            args.preset,
            icod_distill::model::PRESETS.join(", ")
        );
    };
    if args.batch == 0 || args.decisions == 0 {
        anyhow::bail!("--batch and --decisions must be at least 1");
    }
    if let Some(dir) = &args.write_twin {
        let r = icod_distill::train::step_twin::write_twin_reference(
            &cfg,
            args.batch,
            args.decisions,
            dir,
        )?;
        println!(
            "{}: {} parameters in {} variables, loss {} (dropout off), written to {}; \
             check and time PyTorch with: python3 scripts/pytorch_twin.py {}",
            args.preset,
            r.parameters,
            r.variables,
            r.loss,
            dir.display(),
            dir.display()
        );
        return Ok(());
    }
    let (threads, shards) = threads_and_shards(args.threads, args.shards, args.batch)?;
    let r = icod_distill::train::bench_step::bench_step(
        &cfg,
        args.batch,
        args.decisions,
        shards,
        args.seconds,
        args.kernels.into(),
    )?;
    if args.json {
        let mut v = serde_json::to_value(&r)?;
        v["preset"] = serde_json::json!(args.preset);
        v["threads"] = serde_json::json!(threads);
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "{} training iteration at batch {}, {} decisions (threads: {threads}, shards: {}, \
         kernels: {:?}): {:.1} ms over {} iterations",
        args.preset, r.batch, r.decisions, r.shards, args.kernels, r.ms_per_iteration, r.iterations
    );
    println!(
        "{:.2} GFLOP per iteration, {:.1} GFLOP/s achieved = {:.1} % of this CPU's sgemm \
         ({:.1} GFLOP/s at n = 2048); peak RSS {}",
        r.gflops_per_iteration,
        r.achieved_gflops_per_s,
        100.0 * r.share_of_sgemm,
        r.sgemm_gflops_per_s,
        r.peak_rss_mib
            .map_or("unknown".to_string(), |m| format!("{m:.0} MiB"))
    );
    Ok(())
}
