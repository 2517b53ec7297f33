//! S1 of ICoD (Sec. 4.4): train a model from scratch by imitation learning.
//!
//! Each iteration runs two rollouts of the same batch, as DUET/GOAT fine-tune: one with teacher
//! forcing (the expert's actions, weight 0.2) and one sampling from the agent (weight 1.0),
//! both supervised by the expert action — the next node on the shortest path from wherever the
//! agent is to the goal. The loss is cross-entropy over valid candidates, averaged over decisions.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle::{Device, Tensor};
use candle_nn::VarMap;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::{load_resume, save_model, save_resume, ResumeState};
use super::optim::{AdamW, AdamWConfig};
use super::reporter::{CheckpointKind, MetricPoint, Reporter};
use super::rollout::{rollout, Policy, RolloutOptions, StepRecord, MAX_ACTION_LEN};
use crate::env::{Dataset, Episode};
use crate::eval::{episode_references, evaluate, Coverage, Summary, TrajectoryRecord};
use crate::model::{Agent, AgentConfig};

pub use icod_api::spec::{S1Settings, StageSettings};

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

    fn mean(self) -> candle::Result<Option<Tensor>> {
        match self.sum {
            Some(s) => Ok(Some((s / self.count.max(1) as f64)?)),
            None => Ok(None),
        }
    }
}

/// Σ_rows −log softmax(logits)[target]. Masked logits (−1e9) get probability 0, so this is
/// cross-entropy over valid candidates only.
pub fn cross_entropy_sum(logits: &Tensor, targets: &Tensor) -> candle::Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, candle::D::Minus1)?;
    let picked = logp.gather(&targets.unsqueeze(1)?, 1)?;
    picked.sum_all()?.neg()
}

/// Greedy rollouts over (up to `limit` episodes of) a split, scored with R2R's metrics.
pub fn evaluate_split(
    agent: &Agent,
    dataset: &Dataset,
    split: &str,
    batch_size: usize,
    limit: usize,
    no_instructions: bool,
) -> anyhow::Result<(Summary, Vec<TrajectoryRecord>)> {
    let episodes = dataset.split(split)?;
    let episodes = if limit > 0 && limit < episodes.len() {
        &episodes[..limit]
    } else {
        episodes
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let opts = RolloutOptions {
        policy: Policy::Greedy,
        max_action_len: MAX_ACTION_LEN,
        train: false,
        frozen_followers: false,
        no_instructions,
    };
    let mut trajectories = Vec::with_capacity(episodes.len());
    for chunk in episodes.chunks(batch_size.max(1)) {
        let batch: Vec<&Episode> = chunk.iter().collect();
        trajectories.extend(rollout(
            &[agent],
            0,
            dataset,
            &batch,
            opts,
            &mut rng,
            |_| Ok(()),
        )?);
    }
    let refs = episode_references(episodes);
    let eval = evaluate(&refs, dataset.graphs(), &trajectories, Coverage::All)?;
    Ok((eval.summary, trajectories))
}

/// Validation metrics as points named `{split}/{metric}`.
pub fn summary_points(split: &str, s: &Summary, iteration: usize) -> Vec<MetricPoint> {
    [
        ("sr", s.sr),
        ("spl", s.spl),
        ("ne", s.ne),
        ("osr", s.osr),
        ("tl", s.tl),
        ("ndtw", s.ndtw),
        ("sdtw", s.sdtw),
    ]
    .into_iter()
    .map(|(k, v)| MetricPoint {
        iteration,
        key: format!("{split}/{k}"),
        value: v,
    })
    .collect()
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
    let best_path = out_dir.join(format!("{name}.best.safetensors"));
    let last_path = out_dir.join(format!("{name}.last.safetensors"));
    let resume_path = out_dir.join(format!("{name}.resume.safetensors"));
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
        let batch: Vec<&Episode> = cursor
            .next_batch(settings.batch_size)
            .into_iter()
            .map(|i| &train[i])
            .collect();
        let mut tf = CeAccumulator::new();
        let opts = RolloutOptions {
            policy: Policy::Expert,
            max_action_len: settings.max_action_len,
            train: true,
            frozen_followers: false,
            no_instructions: false,
        };
        rollout(&[&agent], 0, dataset, &batch, opts, &mut rng, |r| tf.add(r))?;
        let Some(tf) = tf.mean()? else {
            anyhow::bail!("a rollout made no decision");
        };
        let scalar = |t: &Tensor| -> anyhow::Result<f64> { Ok(t.to_scalar::<f32>()? as f64) };
        let mut points = Vec::with_capacity(8);
        let loss = if it < settings.teacher_forcing_only {
            tf.clone()
        } else {
            let mut sample = CeAccumulator::new();
            let opts = RolloutOptions {
                policy: Policy::Sample,
                ..opts
            };
            rollout(&[&agent], 0, dataset, &batch, opts, &mut rng, |r| {
                sample.add(r)
            })?;
            let Some(sample) = sample.mean()? else {
                anyhow::bail!("a rollout made no decision");
            };
            points.push(("loss/sample", scalar(&sample)?));
            ((&tf * settings.teacher_forcing_weight)? + (&sample * settings.sample_weight)?)?
        };
        let info = optimizer.backward_step(&loss)?;
        let step = it + 1;
        points.push(("loss", scalar(&loss)?));
        points.push(("loss/teacher_forcing", scalar(&tf)?));
        points.push(("grad_norm", info.grad_norm));
        points.push(("lr", info.lr));
        let mut points: Vec<MetricPoint> = points
            .into_iter()
            .map(|(key, value)| MetricPoint {
                iteration: step,
                key: key.to_string(),
                value,
            })
            .collect();
        let validate = step % settings.eval_every.max(1) == 0 || step == settings.iterations;
        if validate {
            final_eval.clear();
            for split in ["val_seen", "val_unseen"] {
                if dataset.split(split).is_err() {
                    continue;
                }
                let (s, _) = evaluate_split(
                    &agent,
                    dataset,
                    split,
                    settings.eval_batch_size,
                    settings.eval_episodes,
                    false,
                )?;
                points.extend(summary_points(split, &s, step));
                let is_unseen = split == "val_unseen";
                let score = s.sr + s.spl;
                final_eval.push((split.to_string(), s));
                if is_unseen && best_score.is_none_or(|b| score > b) {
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
