//! Measured speed of one decision step on this CPU: the FPS column of `icod bench infer` and
//! `icod report`, and the `{model}/fps` metric a worker sends after each stage.
//!
//! It lives next to the model (not in the CLI) because both the CLI and the worker time models,
//! and both must time the same work on the same inputs for their numbers to be comparable. The
//! inputs are random but seeded, at the paper's measuring shape ([`PAPER_SETTING`]); the weights
//! do not matter, only the architecture, so a freshly initialised agent times like a trained one.
//!
//! Beside it, what `icod bench infer` and `icod bench step` read their GFLOP/s against: this
//! CPU's own sgemm rate ([`sgemm_gflops_per_s`]), and the shape their FLOPs are counted at
//! ([`measured_shape`]).

use std::time::{Duration, Instant};

use candle::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::train::shards::{parallel_map, split};

use super::{
    Agent, AgentConfig, GraphInput, PanoEncoding, PanoInput, StepShape, PANO_VIEWS, PAPER_SETTING,
};

/// One decision step's inputs at the paper's measuring shape (instruction length 44, 3
/// candidates reachable from 3 of the 36 views, 6 visited nodes), random but seeded: what
/// `icod bench infer` and `icod bench step` time.
pub struct StepInputs {
    pub tokens: Tensor,
    pub text_mask: Tensor,
    pub pano: PanoInput,
    pub view_to_node: Tensor,
    pub node_mask: Tensor,
    pub node_visited: Tensor,
    pub node_steps: Tensor,
    pub node_dist: Tensor,
}

impl StepInputs {
    pub fn new(agent: &Agent, batch: usize) -> candle::Result<StepInputs> {
        inputs(agent, batch)
    }

    /// One fixed walk per shard, of the shard's share of `batch` episodes ([`split`]): what
    /// [`time_steps`] and `icod bench step` give each shard's thread.
    pub fn per_shard(agent: &Agent, batch: usize, shards: usize) -> candle::Result<Vec<Self>> {
        let episodes: Vec<usize> = (0..batch).collect();
        split(&episodes, shards)
            .iter()
            .map(|part| inputs(agent, part.len()))
            .collect()
    }

    /// The graph of one decision: every node embedded as this step's pooled panorama (a
    /// fixed walk: the work, not the values, is what is timed), \[MEM\] as given.
    pub fn graph(&self, pano: &PanoEncoding, mem: &Tensor) -> candle::Result<GraphInput> {
        let n = self.node_mask.dim(1)?;
        Ok(GraphInput {
            view_to_node: self.view_to_node.clone(),
            node_embeds: pano.pooled.unsqueeze(1)?.repeat((1, n, 1))?,
            node_mask: self.node_mask.clone(),
            node_visited: self.node_visited.clone(),
            node_steps: self.node_steps.clone(),
            node_dist: self.node_dist.clone(),
            mem: mem.clone(),
        })
    }

    /// Candidate (unvisited) nodes per episode; they come after the visited ones.
    pub fn candidates(&self) -> usize {
        PAPER_SETTING.cands
    }
}

/// The shape of [`StepInputs`] for `cfg` at `batch`: the paper's measuring point, the
/// instruction cut to what the model reads. What the benches count FLOPs at.
pub fn measured_shape(cfg: &AgentConfig, batch: usize) -> StepShape {
    StepShape {
        batch,
        text_len: PAPER_SETTING.text_len.min(cfg.max_text_len),
        ..PAPER_SETTING
    }
}

fn inputs(agent: &Agent, batch: usize) -> candle::Result<StepInputs> {
    let cfg = agent.config();
    let dev = Device::Cpu;
    let v = PANO_VIEWS;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let len = measured_shape(cfg, batch).text_len;
    let ids: Vec<u32> = (0..batch * len)
        .map(|_| rng.gen_range(0..cfg.vocab_size as u32))
        .collect();
    let feats: Vec<f32> = (0..batch * v * cfg.feat_dim)
        .map(|_| rng.gen::<f32>() - 0.5)
        .collect();
    let angles: Vec<f32> = (0..batch * v * cfg.angle_dim)
        .map(|_| rng.gen::<f32>() - 0.5)
        .collect();
    let (cands, visited) = (PAPER_SETTING.cands, PAPER_SETTING.visited);
    let n = cands + visited;
    let mut v2n = vec![-1i64; batch * v];
    for b in 0..batch {
        for c in 0..cands {
            v2n[b * v + 12 + 4 * c] = (visited + c) as i64;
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
            feats: Tensor::from_vec(feats, (batch, v, cfg.feat_dim), &dev)?,
            angles: Tensor::from_vec(angles, (batch, v, cfg.angle_dim), &dev)?,
            mask: Tensor::ones((batch, v), DType::U8, &dev)?,
        },
        view_to_node: Tensor::from_vec(v2n, (batch, v), &dev)?,
        node_mask: Tensor::ones((batch, n), DType::U8, &dev)?,
        node_visited: Tensor::from_vec(node_visited, (batch, n), &dev)?,
        node_steps: Tensor::from_vec(node_steps, (batch, n), &dev)?,
        node_dist: Tensor::from_vec(node_dist, (batch, n), &dev)?,
    })
}

/// Times one decision (panorama encoding, local and global encoders, fused decision; the text
/// is encoded once per episode and not counted), repeated for `seconds` after 3 warm-up steps
/// and at least 5 times. Returns the steps taken and their wall time; each step decides `batch`
/// episodes, so FPS is `steps / elapsed`.
///
/// With `shards > 1` the batch is cut into that many parts ([`split`]) and every step decides
/// each part on its own thread, as validation decides its batches ([`parallel_map`]): below
/// paper-l's widths candle's multi-threaded matmul gains nothing from a second core at batch 8
/// (issue 15: paper-b, -m and -s ran no faster or slower on two threads than on one), while
/// two halves of the batch keep both cores busy.
pub fn time_steps(
    agent: &Agent,
    batch: usize,
    shards: usize,
    seconds: f64,
) -> candle::Result<(usize, Duration)> {
    if batch == 0 || !(1..=batch).contains(&shards) {
        candle::bail!("time_steps: {shards} shards of a batch of {batch}");
    }
    let parts = StepInputs::per_shard(agent, batch, shards)?;
    // Without dropout (`train = false`) a step draws nothing from its RNG.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let texts = parts
        .iter()
        .map(|x| agent.encode_text(&x.tokens, &x.text_mask, false, &mut rng))
        .collect::<candle::Result<Vec<_>>>()?;
    let mut mems = parts
        .iter()
        .map(|x| agent.initial_mem(x.tokens.dim(0)?, &Device::Cpu))
        .collect::<candle::Result<Vec<_>>>()?;
    let step = |mems: &[Tensor]| -> candle::Result<Vec<Tensor>> {
        parallel_map(&parts, |i, x| {
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let pano = agent.encode_panorama(&x.pano, false, &mut rng)?;
            let graph = x.graph(&pano, &mems[i])?;
            let out = agent.step(&texts[i], &pano, &graph, false, &mut rng)?;
            // Reading the logits forces the whole step to be computed.
            out.logits.sum_all()?.to_scalar::<f32>()?;
            Ok(out.new_mem.detach())
        })
        .into_iter()
        .collect()
    };
    for _ in 0..3 {
        mems = step(&mems)?;
    }
    let start = Instant::now();
    let mut steps = 0;
    while start.elapsed().as_secs_f64() < seconds || steps < 5 {
        mems = step(&mems)?;
        steps += 1;
    }
    Ok((steps, start.elapsed()))
}

/// Decision steps per second of the architecture `cfg` at `batch`, timed with [`time_steps`]
/// for `seconds` on a freshly initialised agent (seed 0) on the CPU: no checkpoint is needed,
/// because the weights do not change the work done.
pub fn steps_per_second(cfg: &AgentConfig, batch: usize, seconds: f64) -> candle::Result<f64> {
    let (agent, _vars) = Agent::build(cfg, 0, &Device::Cpu)?;
    let (steps, elapsed) = time_steps(&agent, batch, 1, seconds)?;
    Ok(steps as f64 / elapsed.as_secs_f64())
}

/// GFLOP/s of candle f32 matmuls of two `n × n` matrices on this CPU (best of 3, after a
/// warm-up), `copies` of them at once on as many threads: with shards, the machine's rate is
/// that of every shard's thread multiplying at the same time.
pub fn sgemm_gflops_per_s(n: usize, copies: usize) -> candle::Result<f64> {
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1., (n, n), &dev)?;
    let b = Tensor::randn(0f32, 1., (n, n), &dev)?;
    let copies: Vec<usize> = (0..copies.max(1)).collect();
    let multiply = || -> candle::Result<f64> {
        let start = Instant::now();
        parallel_map(&copies, |_, _| a.matmul(&b).map(drop))
            .into_iter()
            .collect::<candle::Result<Vec<()>>>()?;
        // N.B. candle's CPU ops are eager: the products are done when `matmul` returns.
        Ok(start.elapsed().as_secs_f64())
    };
    multiply()?;
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        best = best.min(multiply()?);
    }
    Ok(copies.len() as f64 * 2.0 * (n as f64).powi(3) / best / 1e9)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_steps_runs_at_least_five_steps() {
        let cfg = AgentConfig::preset("tiny-s").unwrap();
        let (agent, _vars) = Agent::build(&cfg, 0, &Device::Cpu).unwrap();
        for (batch, shards) in [(1, 1), (2, 1), (3, 2)] {
            let (steps, elapsed) = time_steps(&agent, batch, shards, 0.0).unwrap();
            assert!(steps >= 5, "batch {batch}, {shards} shards: {steps} steps");
            assert!(elapsed > Duration::ZERO);
        }
        let fps = steps_per_second(&cfg, 1, 0.0).unwrap();
        assert!(fps.is_finite() && fps > 0.0, "{fps}");
    }

    #[test]
    fn time_steps_refuses_more_shards_than_episodes() {
        let cfg = AgentConfig::preset("tiny-s").unwrap();
        let (agent, _vars) = Agent::build(&cfg, 0, &Device::Cpu).unwrap();
        for (batch, shards) in [(2, 3), (2, 0), (0, 1)] {
            let err = time_steps(&agent, batch, shards, 0.0).unwrap_err();
            assert!(
                err.to_string()
                    .contains(&format!("{shards} shards of a batch of {batch}")),
                "{err}"
            );
        }
    }
}
