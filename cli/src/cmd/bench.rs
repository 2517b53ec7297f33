//! `icod bench …`: measured speed on this CPU. Numbers here are measurements, never asserted in
//! tests (these machines are noisy); set `RAYON_NUM_THREADS` to fix the thread count.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle::{DType, Device, Tensor};
use clap::{Args, Subcommand};
use icod_distill::model::{Agent, GraphInput, PanoInput, PAPER_SETTING};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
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
    }
}

/// One decision step's inputs at the paper's measuring shape (instruction length 44, 3
/// candidates reachable from 3 of the 36 views, 6 visited nodes), random but seeded.
struct StepInputs {
    tokens: Tensor,
    text_mask: Tensor,
    pano: PanoInput,
    view_to_node: Tensor,
    node_mask: Tensor,
    node_visited: Tensor,
    node_steps: Tensor,
    node_dist: Tensor,
}

fn inputs(agent: &Agent, batch: usize) -> candle::Result<StepInputs> {
    let cfg = agent.config();
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let len = PAPER_SETTING.text_len.min(cfg.max_text_len);
    let ids: Vec<u32> = (0..batch * len)
        .map(|_| rng.gen_range(0..cfg.vocab_size as u32))
        .collect();
    let feats: Vec<f32> = (0..batch * 36 * cfg.feat_dim)
        .map(|_| rng.gen::<f32>() - 0.5)
        .collect();
    let angles: Vec<f32> = (0..batch * 36 * cfg.angle_dim)
        .map(|_| rng.gen::<f32>() - 0.5)
        .collect();
    let (cands, visited) = (PAPER_SETTING.cands, PAPER_SETTING.visited);
    let n = cands + visited;
    let mut v2n = vec![-1i64; batch * 36];
    for b in 0..batch {
        for c in 0..cands {
            v2n[b * 36 + 12 + 4 * c] = (visited + c) as i64;
        }
    }
    let node_visited: Vec<u8> = (0..batch * n).map(|i| ((i % n) < visited) as u8).collect();
    let node_steps: Vec<u32> = (0..batch * n)
        .map(|i| ((i % n).min(visited - 1)) as u32)
        .collect();
    let node_dist: Vec<f32> = (0..batch * n).map(|i| (i % n) as f32 * 1.7).collect();
    Ok(StepInputs {
        tokens: Tensor::from_vec(ids, (batch, len), &dev)?,
        text_mask: Tensor::ones((batch, len), DType::U8, &dev)?,
        pano: PanoInput {
            feats: Tensor::from_vec(feats, (batch, 36, cfg.feat_dim), &dev)?,
            angles: Tensor::from_vec(angles, (batch, 36, cfg.angle_dim), &dev)?,
            mask: Tensor::ones((batch, 36), DType::U8, &dev)?,
        },
        view_to_node: Tensor::from_vec(v2n, (batch, 36), &dev)?,
        node_mask: Tensor::ones((batch, n), DType::U8, &dev)?,
        node_visited: Tensor::from_vec(node_visited, (batch, n), &dev)?,
        node_steps: Tensor::from_vec(node_steps, (batch, n), &dev)?,
        node_dist: Tensor::from_vec(node_dist, (batch, n), &dev)?,
    })
}

/// Times one decision (panorama encoding, local and global encoders, fused decision; the text
/// is encoded once per episode and not counted), repeated for `seconds`.
pub fn time_steps(agent: &Agent, batch: usize, seconds: f64) -> candle::Result<(usize, Duration)> {
    let x = inputs(agent, batch)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let text = agent.encode_text(&x.tokens, &x.text_mask, false, &mut rng)?;
    let mut mem = agent.initial_mem(batch, &Device::Cpu)?;
    let n = x.node_mask.dim(1)?;
    let mut one = |mem: &Tensor| -> candle::Result<Tensor> {
        let pano = agent.encode_panorama(&x.pano, false, &mut rng)?;
        let nodes = pano.pooled.unsqueeze(1)?.repeat((1, n, 1))?;
        let graph = GraphInput {
            view_to_node: x.view_to_node.clone(),
            node_embeds: nodes,
            node_mask: x.node_mask.clone(),
            node_visited: x.node_visited.clone(),
            node_steps: x.node_steps.clone(),
            node_dist: x.node_dist.clone(),
            mem: mem.clone(),
        };
        let out = agent.step(&text, &pano, &graph, false, &mut rng)?;
        // Reading the logits forces the whole step to be computed.
        out.logits.sum_all()?.to_scalar::<f32>()?;
        Ok(out.new_mem.detach())
    };
    for _ in 0..3 {
        mem = one(&mem)?;
    }
    let start = Instant::now();
    let mut steps = 0;
    while start.elapsed().as_secs_f64() < seconds || steps < 5 {
        mem = one(&mem)?;
        steps += 1;
    }
    Ok((steps, start.elapsed()))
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
