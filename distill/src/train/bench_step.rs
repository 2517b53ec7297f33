//! One training iteration on a fixed synthetic walk, timed: `icod bench step` (issue 15).
//!
//! What a training iteration of S1 does to the model, without the environment, the data
//! loader or validation: encode the instruction, then per decision encode the panorama, run
//! [`Agent::step`] and add the step's cross-entropy; one backward pass; gradient clipping and
//! AdamW. The inputs are the seeded random ones of the FPS measurement
//! ([`crate::model::StepInputs`]) at the paper's shape (instruction 44 tokens, 3 candidates, 6
//! visited nodes), the same every decision, so the work is fixed and comparable across builds
//! and machines. Dropout is on, as in training.
//!
//! The FLOPs are the analytic ones of [`icod_api::flops`] (matrix products only), of the work
//! icod does: forward = the text encoder and the cross-modal layers' projections of its output
//! once ([`episode_flops`]) plus `decisions` decisions ([`decision_flops`]), and a training
//! iteration counts 3× forward (the backward pass of a matrix product is two products of the
//! same size). Beside it the machine's own sgemm rate is measured in the same run, with a
//! candle matmul of 2048 × 2048, so "GFLOP/s achieved" reads against what this CPU can do.
//!
//! With `shards > 1` the iteration is S1's data parallelism ([`super::shards`]): the batch in
//! that many parts, each rolled out and back-propagated on its own thread, the gradients
//! summed before one AdamW step — the same loss and gradient as one part of the whole batch.

use std::time::Instant;

use candle::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::loss::cross_entropy_sum;
use super::memory::peak_rss_mib;
use super::optim::{AdamW, AdamWConfig};
use super::shards::{parallel_map, shard_seeds, sum_grads};
use super::trainer::named_vars;
use crate::model::fused::{with_kernels, Kernels};
use crate::model::{
    decision_flops, episode_flops, measured_shape, sgemm_gflops_per_s, Agent, AgentConfig,
    StepInputs,
};

/// What [`bench_step`] measured.
#[derive(Debug, Clone, Serialize)]
pub struct StepBench {
    /// The kernels the layers ran on.
    pub kernels: Kernels,
    pub batch: usize,
    pub decisions: usize,
    /// Parts of the batch rolled out and back-propagated on their own threads.
    pub shards: usize,
    /// Timed iterations (after one warm-up iteration).
    pub iterations: usize,
    pub ms_per_iteration: f64,
    /// Analytic GFLOPs of one training iteration (3× forward).
    pub gflops_per_iteration: f64,
    /// `gflops_per_iteration` over the measured time.
    pub achieved_gflops_per_s: f64,
    /// This machine's sgemm rate through candle (n = 2048), measured in the same run (as
    /// many products at once as there are shards).
    pub sgemm_gflops_per_s: f64,
    /// `achieved / sgemm`.
    pub share_of_sgemm: f64,
    /// The process's peak resident memory so far (Linux `VmHWM`), MiB.
    pub peak_rss_mib: Option<f64>,
}

/// Times training iterations of the architecture `cfg` (a fresh agent, seed 0) for at least
/// `seconds` and at least 3 iterations, its layers on `kernels`, the batch in `shards` parts
/// on as many threads.
pub fn bench_step(
    cfg: &AgentConfig,
    batch: usize,
    decisions: usize,
    shards: usize,
    seconds: f64,
    kernels: Kernels,
) -> anyhow::Result<StepBench> {
    anyhow::ensure!(batch >= 1, "batch must be at least 1");
    anyhow::ensure!(decisions >= 1, "decisions must be at least 1");
    anyhow::ensure!(
        (1..=batch).contains(&shards),
        "shards must be in 1..=batch ({batch})"
    );
    timed(cfg, batch, decisions, shards, seconds, kernels)
}

fn timed(
    cfg: &AgentConfig,
    batch: usize,
    decisions: usize,
    shards: usize,
    seconds: f64,
    kernels: Kernels,
) -> anyhow::Result<StepBench> {
    let dev = Device::Cpu;
    let (agent, varmap) = Agent::build(cfg, 0, &dev)?;
    let parts = StepInputs::per_shard(&agent, batch, shards)?;
    let vars: Vec<candle::Var> = varmap.all_vars();
    let mut optimizer =
        AdamW::new(named_vars(&varmap), optimizer_config())?.with_threads(parts.len());
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut iteration = || -> anyhow::Result<()> {
        let seeds = shard_seeds(&mut rng, parts.len());
        // N.B. the kernels switch is per thread: each shard's thread sets it again.
        let stores = parallel_map(&parts, |i, x| {
            with_kernels(kernels, || -> anyhow::Result<_> {
                let mut rng = ChaCha8Rng::seed_from_u64(seeds[i]);
                let loss = iteration_loss(&agent, x, decisions, true, &mut rng)?;
                // Each part's loss is its sum over the whole batch's count.
                let share = x.tokens.dim(0)? as f64 / batch as f64;
                Ok((loss * share)?.backward()?)
            })
        })
        .into_iter()
        .collect::<anyhow::Result<Vec<_>>>()?;
        let grads = sum_grads(stores, &vars)?;
        optimizer.step_with(&grads)?;
        Ok(())
    };
    iteration()?;
    let start = Instant::now();
    let mut iterations = 0;
    while iterations < 3 || start.elapsed().as_secs_f64() < seconds {
        iteration()?;
        iterations += 1;
    }
    let per_iteration = start.elapsed().as_secs_f64() / iterations as f64;
    let shape = measured_shape(cfg, batch);
    let forward = episode_flops(cfg, shape) + decisions as u64 * decision_flops(cfg, shape);
    let gflops = 3.0 * forward as f64 / 1e9;
    let achieved = gflops / per_iteration;
    let sgemm = sgemm_gflops_per_s(2048, parts.len())?;
    Ok(StepBench {
        kernels,
        batch,
        decisions,
        shards: parts.len(),
        iterations,
        ms_per_iteration: per_iteration * 1e3,
        gflops_per_iteration: gflops,
        achieved_gflops_per_s: achieved,
        sgemm_gflops_per_s: sgemm,
        share_of_sgemm: achieved / sgemm,
        peak_rss_mib: peak_rss_mib(),
    })
}

/// The optimizer of the timed iterations: AdamW at lr 1e-4 with its default betas, ε and
/// weight decay (on matrices only), the gradients clipped to a global norm of 2.
pub(super) fn optimizer_config() -> AdamWConfig {
    AdamWConfig {
        lr: 1e-4,
        max_grad_norm: Some(2.0),
        ..Default::default()
    }
}

/// The loss of one training iteration on the fixed walk `x`: the instruction encoded once,
/// then per decision the panorama, [`Agent::step`] and the cross-entropy against the first
/// candidate, averaged over batch and decisions. With `train`, dropout is on, drawn from `rng`.
pub(super) fn iteration_loss(
    agent: &Agent,
    x: &StepInputs,
    decisions: usize,
    train: bool,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<Tensor> {
    let dev = Device::Cpu;
    let batch = x.tokens.dim(0)?;
    // The first candidate node: logit `visited + 1` (logit 0 is stop, node k is logit k + 1).
    let visited = x.node_visited.dim(1)? - x.candidates();
    let target = Tensor::full((visited + 1) as u32, batch, &dev)?;
    let text = agent.encode_text(&x.tokens, &x.text_mask, train, rng)?;
    let mut mem = agent.initial_mem(batch, &dev)?;
    let mut loss: Option<Tensor> = None;
    for _ in 0..decisions {
        let pano = agent.encode_panorama(&x.pano, train, rng)?;
        let graph = x.graph(&pano, &mem)?;
        let out = agent.step(&text, &pano, &graph, train, rng)?;
        let ce = cross_entropy_sum(&out.logits, &target)?;
        loss = Some(match loss {
            Some(l) => (l + ce)?,
            None => ce,
        });
        mem = out.new_mem;
    }
    Ok((loss.expect("decisions ≥ 1") / (batch * decisions) as f64)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{flops_per_step, text_keys_flops, StepShape};

    #[test]
    fn a_training_iteration_runs_and_counts_three_times_forward() {
        let cfg = AgentConfig::preset("tiny-s").unwrap();
        let r = bench_step(&cfg, 2, 2, 1, 0.0, Kernels::Fused).unwrap();
        assert!(r.iterations >= 3);
        assert!(r.ms_per_iteration > 0.0);
        let shape = StepShape {
            batch: 2,
            ..crate::model::PAPER_SETTING
        };
        // Two decisions: the paper's step twice, less one text encoder and one projection of
        // its output for the cross-modal layers (done once per episode).
        let c = flops_per_step(&cfg, shape);
        let forward = 2 * c.total() - c.text - text_keys_flops(&cfg, shape);
        assert!((r.gflops_per_iteration - 3.0 * forward as f64 / 1e9).abs() < 1e-12);
        assert!(r.peak_rss_mib.is_some_and(|m| m > 0.0));
        let dt = std::time::Duration::from_secs_f64(r.ms_per_iteration / 1e3);
        assert!((r.achieved_gflops_per_s - r.gflops_per_iteration / dt.as_secs_f64()).abs() < 1e-6);
    }

    fn max_abs(t: &Tensor) -> f32 {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// A whole training iteration of the demo teacher's architecture (dropout on, same seed):
    /// the loss and every variable's gradient are the same, up to float reordering, whether
    /// the layers run icod's fused kernels or candle's composed ops.
    #[test]
    fn a_whole_iteration_has_the_same_loss_and_gradients_on_fused_and_candle_kernels() {
        let cfg = AgentConfig::preset("tiny-l").unwrap();
        let (agent, varmap) = Agent::build(&cfg, 0, &Device::Cpu).unwrap();
        let x = StepInputs::new(&agent, 3).unwrap();
        let run = |k: Kernels| {
            with_kernels(k, || {
                let mut rng = ChaCha8Rng::seed_from_u64(7);
                let loss = iteration_loss(&agent, &x, 3, true, &mut rng).unwrap();
                let grads = loss.backward().unwrap();
                (loss.to_scalar::<f32>().unwrap(), grads)
            })
        };
        let (loss_f, grads_f) = run(Kernels::Fused);
        let (loss_c, grads_c) = run(Kernels::Candle);
        assert!(
            (loss_f - loss_c).abs() <= 1e-5 * loss_c.abs(),
            "{loss_f} vs {loss_c}"
        );
        let vars = named_vars(&varmap);
        assert!(vars.len() > 100, "{} variables", vars.len());
        // N.B. a few biases are invariant under the candidates' softmax (every candidate's
        // logit shifts alike), so their exact gradient is 0 and what either path computes is
        // rounding (~1e-10): each gradient is compared at the larger of its own scale and a
        // ten-thousandth of the largest gradient of the model.
        let grad = |g: &candle::backprop::GradStore, name: &str, var: &candle::Var, path: &str| {
            g.get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient on {path}"))
                .clone()
        };
        let pairs: Vec<(&String, Tensor, Tensor)> = vars
            .iter()
            .map(|(name, var)| {
                let f = grad(&grads_f, name, var, "the fused kernels");
                let c = grad(&grads_c, name, var, "candle's ops");
                (name, f, c)
            })
            .collect();
        let largest = pairs
            .iter()
            .map(|(_, _, c)| max_abs(c))
            .fold(0f32, f32::max);
        assert!(largest > 0.0);
        let mut bad = Vec::new();
        for (name, f, c) in &pairs {
            let scale = max_abs(c).max(1e-4 * largest);
            let d = max_abs(&(f - c).unwrap()) / scale;
            if d >= 1e-4 {
                bad.push(format!("{name}: {d} of its scale {scale:e}"));
            }
        }
        bad.sort();
        assert!(bad.is_empty(), "gradients differ:\n{}", bad.join("\n"));
    }
}
