//! S1 of ICoD (Sec. 4.4): train a model from scratch by imitation learning.
//!
//! Each iteration runs two rollouts of the same batch, as DUET/GOAT fine-tune: one with teacher
//! forcing (the expert's actions, weight 0.2) and one sampling from the agent (weight 1.0),
//! both supervised by the expert action — the next node on the shortest path from wherever the
//! agent is to the goal. The loss is cross-entropy over valid candidates, averaged over decisions.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle::backprop::GradStore;
use candle::{Device, Tensor, Var};
use candle_nn::VarMap;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::{load_resume, save_model, save_resume, ResumeState};
use super::grounding::grounding_grads;
use super::optim::{AdamW, AdamWConfig};
use super::reporter::{CheckpointKind, MetricPoint, Reporter};
use super::rollout::{rollout, Policy, RolloutOptions, StepRecord};
use super::shards::{parallel_map, shard_seeds, split, sum_grads};
use super::stage_dir::StageDir;
use super::validation::{selection_score, validate_splits};
use crate::env::{Dataset, Episode};
use crate::eval::Summary;
use crate::model::{Agent, AgentConfig};

pub use icod_api::spec::{S1Settings, StageSettings};
// Where they were first written; `train::validation` is their home.
pub use super::validation::{evaluate_split, summary_points};

/// What S1 produced.
#[derive(Debug, Clone)]
pub struct S1Outcome {
    pub best: Option<PathBuf>,
    pub last: PathBuf,
    pub best_step: Option<usize>,
    /// Validation of the best checkpoint, per split (empty without a best one).
    pub best_eval: Vec<(String, Summary)>,
    /// Validation at the last iteration, per split.
    pub final_eval: Vec<(String, Summary)>,
}

/// Sum of cross-entropy over the decisions of a rollout, and their count.
struct CeAccumulator {
    sum: Option<Tensor>,
    count: usize,
}

impl CeAccumulator {
    fn new() -> Self {
        CeAccumulator {
            sum: None,
            count: 0,
        }
    }

    fn add(&mut self, rec: &StepRecord) -> candle::Result<()> {
        let ce = cross_entropy_sum(&rec.outputs[0].logits, rec.targets)?;
        self.sum = Some(match self.sum.take() {
            Some(s) => (s + ce)?,
            None => ce,
        });
        self.count += rec.active.len();
        Ok(())
    }
}

/// Σ_rows −log softmax(logits)[target]. Masked logits (−1e9) get probability 0, so this is
/// cross-entropy over valid candidates only.
pub fn cross_entropy_sum(logits: &Tensor, targets: &Tensor) -> candle::Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, candle::D::Minus1)?;
    let picked = logp.gather(&targets.unsqueeze(1)?, 1)?;
    picked.sum_all()?.neg()
}

/// The training data order: a fresh permutation per epoch, derived from the seed alone, so a
/// resumed run continues with exactly the batches the uninterrupted run would have seen.
pub struct DataCursor {
    seed: u64,
    len: usize,
    pub epoch: u64,
    pub position: usize,
    order: Vec<usize>,
}

impl DataCursor {
    pub fn new(seed: u64, len: usize, epoch: u64, position: usize) -> Self {
        let mut c = DataCursor {
            seed,
            len,
            epoch,
            position,
            order: vec![],
        };
        c.shuffle();
        c
    }

    fn shuffle(&mut self) {
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.seed ^ 0x5eed_da7a ^ self.epoch.wrapping_mul(0x9e37_79b9),
        );
        self.order = (0..self.len).collect();
        self.order.shuffle(&mut rng);
    }

    pub fn next_batch(&mut self, size: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(size);
        while out.len() < size.min(self.len) {
            if self.position >= self.len {
                self.epoch += 1;
                self.position = 0;
                self.shuffle();
            }
            out.push(self.order[self.position]);
            self.position += 1;
        }
        out
    }
}

/// One iteration's imitation learning: gradients and the losses reported.
struct ImitationStep {
    grads: GradStore,
    loss: f64,
    teacher_forcing: f64,
    sample: Option<f64>,
}

/// One shard's rollouts: cross-entropy sums and decision counts.
struct ShardLosses {
    teacher_forcing: CeAccumulator,
    sample: Option<CeAccumulator>,
}

/// The teacher-forcing rollout (and, in the sampling phase, the sampling rollout) of `batch`,
/// in `settings.shards` shards on as many threads, and the gradient of the iteration's loss:
/// each rollout's cross-entropy averaged over all its decisions in the batch, weighted
/// (teacher forcing alone has weight 1). Each shard back-propagates its part of that loss
/// on its own thread; the parts sum to the whole.
fn imitation_grads(
    agent: &Agent,
    vars: &[Var],
    dataset: &Dataset,
    batch: &[&Episode],
    settings: &S1Settings,
    sample_phase: bool,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<ImitationStep> {
    let parts = split(batch, settings.shards);
    let jobs: Vec<(&[&Episode], u64)> = parts
        .iter()
        .copied()
        .zip(shard_seeds(rng, parts.len()))
        .collect();
    let opts = RolloutOptions {
        policy: Policy::Expert,
        max_action_len: settings.max_action_len,
        train: true,
        frozen_followers: false,
        no_instructions: false,
    };
    let shards = parallel_map(
        &jobs,
        |_, &(episodes, seed)| -> candle::Result<ShardLosses> {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut teacher_forcing = CeAccumulator::new();
            rollout(&[agent], 0, dataset, episodes, opts, &mut rng, |r| {
                teacher_forcing.add(r)
            })?;
            let sample = if sample_phase {
                let mut acc = CeAccumulator::new();
                let opts = RolloutOptions {
                    policy: Policy::Sample,
                    ..opts
                };
                rollout(&[agent], 0, dataset, episodes, opts, &mut rng, |r| {
                    acc.add(r)
                })?;
                Some(acc)
            } else {
                None
            };
            Ok(ShardLosses {
                teacher_forcing,
                sample,
            })
        },
    )
    .into_iter()
    .collect::<candle::Result<Vec<_>>>()?;

    let (w_tf, w_sample) = if sample_phase {
        (settings.teacher_forcing_weight, settings.sample_weight)
    } else {
        (1.0, 0.0)
    };
    let tf_count: usize = shards.iter().map(|s| s.teacher_forcing.count).sum();
    let sample_count: usize = shards
        .iter()
        .filter_map(|s| s.sample.as_ref())
        .map(|s| s.count)
        .sum();
    anyhow::ensure!(
        tf_count > 0 && (!sample_phase || sample_count > 0),
        "a rollout made no decision"
    );
    let mut parts = Vec::with_capacity(shards.len());
    let (mut tf_sum, mut sample_sum) = (0f64, 0f64);
    for shard in &shards {
        let mut part: Option<Tensor> = None;
        let mut add = |t: Tensor| -> candle::Result<()> {
            part = Some(match part.take() {
                Some(p) => (p + t)?,
                None => t,
            });
            Ok(())
        };
        if let Some(sum) = &shard.teacher_forcing.sum {
            tf_sum += sum.to_scalar::<f32>()? as f64;
            add((sum * (w_tf / tf_count as f64))?)?;
        }
        if let Some(sum) = shard.sample.as_ref().and_then(|s| s.sum.as_ref()) {
            sample_sum += sum.to_scalar::<f32>()? as f64;
            add((sum * (w_sample / sample_count as f64))?)?;
        }
        parts.extend(part);
    }
    let stores = parallel_map(&parts, |_, loss| loss.backward())
        .into_iter()
        .collect::<candle::Result<Vec<_>>>()?;
    let teacher_forcing = tf_sum / tf_count as f64;
    let sample = sample_phase.then(|| sample_sum / sample_count as f64);
    Ok(ImitationStep {
        grads: sum_grads(stores, vars)?,
        loss: w_tf * teacher_forcing + w_sample * sample.unwrap_or(0.0),
        teacher_forcing,
        sample,
    })
}

/// Runs S1 for the model `name`, writing checkpoints into `out_dir`. With `resume`, continues
/// the run that wrote that resume checkpoint.
pub fn run_s1(
    name: &str,
    cfg: &AgentConfig,
    settings: &S1Settings,
    dataset: &Dataset,
    out_dir: &Path,
    resume: Option<&Path>,
    reporter: &mut dyn Reporter,
) -> anyhow::Result<S1Outcome> {
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let train = dataset.split("train")?;
    anyhow::ensure!(!train.is_empty(), "the train split is empty");
    let (agent, varmap) = Agent::build(cfg, settings.seed, &Device::Cpu)?;
    let mut optimizer = AdamW::new(named_vars(&varmap), AdamWConfig::from_stage(settings))?;
    let vars: Vec<Var> = named_vars(&varmap).into_iter().map(|(_, v)| v).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mut cursor = DataCursor::new(settings.seed, train.len(), 0, 0);
    let (mut best_score, mut best_step) = (None::<f64>, None::<usize>);
    let mut best_eval: Vec<(String, Summary)> = Vec::new();
    let mut start = 0;
    if let Some(path) = resume {
        let r = load_resume(path)?;
        anyhow::ensure!(
            &r.config == cfg,
            "{}: the resume checkpoint was written for another model config",
            path.display()
        );
        super::checkpoint::assign_vars(path, &varmap, &r.tensors, "model.")?;
        optimizer.load_state(&r.optimizer_state(), r.state.step)?;
        rng = ChaCha8Rng::from_seed(r.state.rng_seed);
        rng.set_stream(r.state.rng_stream);
        rng.set_word_pos(r.state.rng_word_pos);
        cursor = DataCursor::new(settings.seed, train.len(), r.state.epoch, r.state.cursor);
        best_score = r.state.best_score;
        best_eval = r.state.best_eval.clone();
        best_step = r.state.best_step;
        start = r.state.step;
    }
    let vocab_json = (!dataset.uses_encodings()).then(|| dataset.vocab().to_json());
    let dir = StageDir::new(out_dir);
    let best_path = dir.checkpoint(name, CheckpointKind::Best);
    if best_step.is_some() && !best_path.is_file() {
        // The best checkpoint the resume record names is not here (an upload of it that never
        // got through): forget it rather than hand on a file that does not exist. The next
        // validation writes a new best.
        tracing::warn!(file = %best_path.display(), step = ?best_step,
                       "resuming without the recorded best checkpoint; keeping the next best");
        (best_score, best_step) = (None, None);
        best_eval.clear();
    }
    let last_path = dir.checkpoint(name, CheckpointKind::Last);
    let resume_path = dir.checkpoint(name, CheckpointKind::Resume);
    let write_resume = |optimizer: &AdamW,
                        rng: &ChaCha8Rng,
                        cursor: &DataCursor,
                        step: usize,
                        best_score: Option<f64>,
                        best_step: Option<usize>,
                        best_eval: &[(String, Summary)]|
     -> anyhow::Result<()> {
        let state = ResumeState {
            step,
            rng_seed: rng.get_seed(),
            rng_stream: rng.get_stream(),
            rng_word_pos: rng.get_word_pos(),
            epoch: cursor.epoch,
            cursor: cursor.position,
            best_score,
            best_step,
            extra: Default::default(),
            best_eval: best_eval.to_vec(),
        };
        save_resume(
            &resume_path,
            &varmap,
            cfg,
            optimizer.state_tensors(),
            &state,
        )?;
        Ok(())
    };

    let mut final_eval = Vec::new();
    for it in start..settings.iterations {
        if reporter.should_stop() {
            write_resume(
                &optimizer, &rng, &cursor, it, best_score, best_step, &best_eval,
            )?;
            reporter.checkpoint(name, CheckpointKind::Resume, it, &resume_path)?;
            anyhow::bail!("stopped at iteration {it} of {}", settings.iterations);
        }
        if it < settings.grounding_iterations {
            let batch: Vec<&Episode> = cursor
                .next_batch(settings.grounding_batch_size)
                .into_iter()
                .map(|i| &train[i])
                .collect();
            let g = grounding_grads(&agent, &vars, dataset, &batch, settings.shards, &mut rng)?;
            let info = optimizer.step_with(&g.grads)?;
            let step = it + 1;
            let points = MetricPoint::at(
                step,
                [
                    ("loss/grounding", g.loss),
                    ("grounding/accuracy", g.accuracy),
                    ("grad_norm", info.grad_norm),
                    ("lr", info.lr),
                ],
            );
            reporter.metrics(&points)?;
            reporter.progress(step, settings.iterations);
            if step == settings.grounding_iterations {
                super::memory::release_free_memory();
            }
            if settings.resume_every > 0 && step % settings.resume_every == 0 {
                write_resume(
                    &optimizer, &rng, &cursor, step, best_score, best_step, &best_eval,
                )?;
                reporter.checkpoint(name, CheckpointKind::Resume, step, &resume_path)?;
            }
            continue;
        }
        let batch: Vec<&Episode> = cursor
            .next_batch(settings.batch_size)
            .into_iter()
            .map(|i| &train[i])
            .collect();
        let sample_phase = it >= settings.teacher_forcing_only;
        let im = imitation_grads(
            &agent,
            &vars,
            dataset,
            &batch,
            settings,
            sample_phase,
            &mut rng,
        )?;
        let mut points = Vec::with_capacity(8);
        if let Some(sample) = im.sample {
            points.push(("loss/sample", sample));
        }
        let info = optimizer.step_with(&im.grads)?;
        let step = it + 1;
        points.push(("loss", im.loss));
        points.push(("loss/teacher_forcing", im.teacher_forcing));
        points.push(("grad_norm", info.grad_norm));
        points.push(("lr", info.lr));
        let mut points = MetricPoint::at(step, points);
        let validate = step % settings.eval_every.max(1) == 0 || step == settings.iterations;
        if validate {
            final_eval = validate_splits(
                &agent,
                dataset,
                settings.eval_batch_size,
                settings.eval_episodes,
            )?;
            for (split, s) in &final_eval {
                points.extend(summary_points(split, s, step));
            }
            if let Some(score) = selection_score(&final_eval) {
                if best_score.is_none_or(|b| score > b) {
                    best_score = Some(score);
                    best_step = Some(step);
                    best_eval = final_eval.clone();
                    save_model(&best_path, &varmap, cfg, vocab_json.as_deref())?;
                    reporter.checkpoint(name, CheckpointKind::Best, step, &best_path)?;
                }
            }
        }
        reporter.metrics(&points)?;
        reporter.progress(step, settings.iterations);
        if settings.resume_every > 0
            && step % settings.resume_every == 0
            && step < settings.iterations
        {
            write_resume(
                &optimizer, &rng, &cursor, step, best_score, best_step, &best_eval,
            )?;
            reporter.checkpoint(name, CheckpointKind::Resume, step, &resume_path)?;
        }
    }
    save_model(&last_path, &varmap, cfg, vocab_json.as_deref())?;
    reporter.checkpoint(name, CheckpointKind::Last, settings.iterations, &last_path)?;
    Ok(S1Outcome {
        best: best_step.map(|_| best_path),
        last: last_path,
        best_step,
        best_eval,
        final_eval,
    })
}

/// The variables of a VarMap with their names.
pub fn named_vars(varmap: &VarMap) -> Vec<(String, candle::Var)> {
    let data = varmap.data().lock().expect("varmap lock");
    data.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
}
