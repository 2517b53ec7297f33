//! S1 of ICoD (Sec. 4.4): train a model from scratch by imitation learning, as a step of the
//! one training loop (`train::trainer`).
//!
//! Each iteration runs two rollouts of the same batch, as DUET/GOAT fine-tune: one with teacher
//! forcing (the expert's actions, weight 0.2) and one sampling from the agent (weight 1.0),
//! both supervised by the expert action — the next node on the shortest path from wherever the
//! agent is to the goal. The loss is cross-entropy over valid candidates, summed over each
//! episode's decisions and averaged over episodes (or averaged over decisions, `loss_mean_over`).

use candle::backprop::GradStore;
use candle::{Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::loss::cross_entropy_sum;
use super::rollout::{rollout, Policy, RolloutOptions, StepRecord};
use super::shards::{parallel_map, shard_seeds, split, sum_grads};
use super::trainer::{Learner, StageStep};
use crate::env::{Dataset, Episode};
use crate::model::Agent;

pub use icod_api::spec::{LossMean, S1Settings, StageSettings};

/// Sum of cross-entropy over the decisions of a rollout, and their and its episodes' counts.
struct CeAccumulator {
    sum: Option<Tensor>,
    decisions: usize,
    episodes: usize,
}

impl CeAccumulator {
    fn new() -> Self {
        CeAccumulator {
            sum: None,
            decisions: 0,
            episodes: 0,
        }
    }

    /// What the sum is divided by under `mean_over`.
    fn count(&self, mean_over: LossMean) -> usize {
        match mean_over {
            LossMean::Episodes => self.episodes,
            LossMean::Decisions => self.decisions,
        }
    }

    fn add(&mut self, rec: &StepRecord) -> candle::Result<()> {
        let ce = cross_entropy_sum(&rec.outputs[0].logits, rec.targets)?;
        self.sum = Some(match self.sum.take() {
            Some(s) => (s + ce)?,
            None => ce,
        });
        self.decisions += rec.active.len();
        if rec.t == 0 {
            self.episodes += rec.active.len();
        }
        Ok(())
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
/// each rollout's cross-entropy averaged over the batch's episodes (or decisions), weighted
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
    let mean_over = settings.loss_mean_over;
    let tf_count: usize = shards
        .iter()
        .map(|s| s.teacher_forcing.count(mean_over))
        .sum();
    let sample_count: usize = shards
        .iter()
        .filter_map(|s| s.sample.as_ref())
        .map(|s| s.count(mean_over))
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

/// S1's iteration: imitation learning of its one model.
pub(crate) struct Imitation<'a> {
    pub settings: &'a StageSettings,
    pub dataset: &'a Dataset,
}

impl StageStep for Imitation<'_> {
    fn step(
        &mut self,
        learners: &[Learner],
        batch: &[&Episode],
        iteration: usize,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<(GradStore, Vec<(String, f64)>)> {
        let [model] = learners else {
            anyhow::bail!("S1 trains one model, not {}", learners.len());
        };
        let sample_phase = iteration >= self.settings.teacher_forcing_only;
        let im = imitation_grads(
            &model.agent,
            &model.vars,
            self.dataset,
            batch,
            self.settings,
            sample_phase,
            rng,
        )?;
        let mut points = Vec::with_capacity(8);
        if let Some(sample) = im.sample {
            points.push((model.key("loss/sample"), sample));
        }
        points.push((model.key("loss"), im.loss));
        points.push((model.key("loss/teacher_forcing"), im.teacher_forcing));
        Ok((im.grads, points))
    }
}
