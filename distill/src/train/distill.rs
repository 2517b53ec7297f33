//! S2, S3 and S4 of ICoD (Sec. 4.4): one runner for the three distillation stages.
//!
//! - S2 / S4 ([`Mode::Distill`]): the teacher is frozen (evaluation mode, no optimizer) and runs
//!   on the student's own trajectory — same observations, same graph — with its own node
//!   embeddings and \[MEM\]; the student learns from L_S2 = α·Σ_i λ_i·γ_n·L_i + (1−α)·CE.
//! - S3 ([`Mode::CoTrain`]): both learn with two optimizers, each distilled from the other with
//!   the other's γ (L_S3^T and L_S3^S, with α_t and α_s), both stepping every iteration. The
//!   student leads the sampling rollout (the public code); `kd.s3_sampling_leader =
//!   "alternate"` hands it to the teacher on odd iterations. As in the public code, the
//!   student continues the KD projections it learned as S2's student (saved with its
//!   checkpoint; `kd.s3_projections = "fresh"` draws new ones), and the teacher's L_feat
//!   compares its own features with the student's projected up by those, detached
//!   (`kd.s3_teacher_features = "own-projection"` gives it a projection of its own instead).
//!
//! A student from scratch (S2, S4) may start with `grounding_iterations` of grounding
//! pre-training, as S1's model does (`train::grounding`); validation waits for them to end.
//! Grounding and the distillation iterations alike split each batch over `shards` threads.
//!
//! Each iteration rolls out like S1: a teacher-forcing rollout and (after
//! `teacher_forcing_only` iterations) a sampling rollout, weighted as S1 weighs them. Every
//! model is validated before training, and that validation seeds each learner's best, so a
//! stage never hands on a model worse than the one it received. The loop around this step —
//! resume, grounding, validation, best and last checkpoints — is `train::trainer`'s.

use std::path::PathBuf;

use candle::backprop::GradStore;
use candle::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::{adopt_projections, load_model};
use super::init_weights::{init_points, new_model, WeightsFile};
use super::kd_loss::{KdAccumulator, RolloutCounts, RolloutLoss, RolloutSums};
use super::reporter::Reporter;
use super::rollout::{rollout, Policy, RolloutOptions};
use super::shards::{parallel_map, shard_seeds, split, sum_grads};
use super::trainer::{
    named_vars, train, validation_points, Learner, LearnerInit, ModelOutcome, StageRun, StageStep,
};
use super::validation::{candidate_splits, validate_splits, Validation};
use crate::env::{Dataset, Episode};
use crate::kd::{
    combine, equal_weights, grad_adjust_weights, grad_norm, mkrw_decision_weights, mkrw_weights,
    KdConfig, KdProjections, KdTotal, LearnedWeights, MkrwDraw, S3Projections, SamplingLeader,
    TeacherFeatures, Weighting,
};
use crate::model::{Ability, Agent, AgentConfig};
use icod_api::spec::StageSettings;

/// Which models learn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// S2 / S4: the teacher is frozen, the student learns.
    Distill,
    /// S3: both learn, each the other's teacher.
    CoTrain,
}

/// Where the student starts.
#[derive(Debug, Clone)]
pub enum StudentInit {
    /// A new model of this config, initialised from the stage seed (S2, S4).
    Scratch(AgentConfig),
    /// A new model of this config that starts from the given weights (`models.X.init`).
    Initialised(AgentConfig, WeightsFile),
    /// An existing checkpoint (S3).
    Checkpoint(PathBuf),
}

/// The models of a distillation stage.
#[derive(Debug, Clone)]
pub struct DistillInputs {
    pub mode: Mode,
    pub teacher_name: String,
    pub teacher: PathBuf,
    pub student_name: String,
    pub student: StudentInit,
}

/// The variables of `ability`'s last layer, where grad-adjust measures gradient norms.
fn last_layer_vars(varmap: &VarMap, cfg: &AgentConfig, ability: Ability) -> Vec<Tensor> {
    let prefix = match ability {
        Ability::Text => format!("text.encoder.layer.{}.", cfg.text_layers - 1),
        Ability::Visual => format!("visual.encoder.layer.{}.", cfg.pano_layers - 1),
        Ability::Local => format!("local.encoder.layer.{}.", cfg.cross_layers - 1),
        Ability::Global => format!("global.encoder.layer.{}.", cfg.cross_layers - 1),
        Ability::Decision => "decision.".to_string(),
    };
    let data = varmap.data().lock().expect("varmap lock");
    data.iter()
        .filter(|(k, _)| k.starts_with(&prefix))
        .map(|(_, v)| v.as_tensor().clone())
        .collect()
}

/// Per-learner λ for this iteration.
fn ability_weights(
    kd: &KdConfig,
    learner: &Learner,
    learned: Option<&LearnedWeights>,
    rollouts: &[(f64, &RolloutLoss)],
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<Tensor> {
    let dev = Device::Cpu;
    let m = rollouts.first().map_or(0, |(_, r)| r.abilities.len());
    let values = match kd.weighting {
        // Drawn per decision and applied as the terms were added (`KdAccumulator`).
        Weighting::Mkrw if kd.mkrw_draw == MkrwDraw::PerDecision => equal_weights(m),
        Weighting::Mkrw => mkrw_weights(m, kd.mkrw_k, kd.mkrw_temperature, rng),
        Weighting::Equal => equal_weights(m),
        Weighting::Learned => {
            let learned = learned.expect("built for `learned`");
            return Ok(learned.weights()?);
        }
        Weighting::GradAdjust => {
            let mut norms = Vec::with_capacity(m);
            for i in 0..m {
                let ability = rollouts[0].1.abilities[i].0;
                let mut loss: Option<Tensor> = None;
                for (w, r) in rollouts {
                    let term = (&r.abilities[i].1 * *w)?;
                    loss = Some(match loss {
                        Some(l) => (l + term)?,
                        None => term,
                    });
                }
                let grads = loss.expect("at least one rollout").backward()?;
                let vars = last_layer_vars(&learner.varmap, &learner.cfg, ability);
                norms.push(grad_norm(&grads, &vars)?);
            }
            grad_adjust_weights(&norms)
        }
    };
    Ok(Tensor::from_vec(values, m, &dev)?)
}

/// What a rollout's weight (S1's 0.2 for teacher forcing, 1 for sampling) multiplies of its KD
/// terms: nothing, as in the paper's L_S2 (Sec. 4.4), where the weights belong to the
/// imitation loss, and in the public code; all of them with `kd.kd_takes_rollout_weight`.
fn kd_rollout_weight(kd: &KdConfig, rollout_weight: f64) -> f64 {
    if kd.kd_takes_rollout_weight {
        rollout_weight
    } else {
        1.0
    }
}

/// One rollout's part of a learner's loss: α·Σ_i λ_i·KD_i + (1−α)·w·CE, with `w` the
/// rollout's weight on the cross-entropy (and on the KD terms with
/// `kd.kd_takes_rollout_weight`) and α the learner's (`alpha`, or `alpha_teacher` for S3's
/// teacher, agent index 0). The parts it reports are the weighted ones it sums.
fn rollout_objective(
    r: &RolloutLoss,
    lambda: &Tensor,
    weight: f64,
    kd: &KdConfig,
    learner_index: usize,
) -> candle::Result<KdTotal> {
    let alpha = match (learner_index, kd.alpha_teacher) {
        (0, Some(alpha_teacher)) => alpha_teacher,
        _ => kd.alpha,
    };
    let kd_weight = kd_rollout_weight(kd, weight);
    let per: Vec<(Ability, Tensor)> = r
        .abilities
        .iter()
        .map(|(a, t)| Ok((*a, (t.reshape(1)? * kd_weight)?)))
        .collect::<candle::Result<_>>()?;
    let ones = Tensor::ones(1, DType::F32, &Device::Cpu)?;
    combine(&per, lambda, &ones, &(&r.ce * weight)?, alpha)
}

/// The `[kd]` a stage of `mode` computes its losses with: S3 normalises by
/// `kd.s3_normalisation` when it is set (the public ICoD script averages), S2 and S4 by
/// `kd.normalisation`.
fn stage_kd(kd: &KdConfig, mode: Mode) -> KdConfig {
    KdConfig {
        normalisation: match (mode, kd.s3_normalisation) {
            (Mode::CoTrain, Some(n)) => n,
            _ => kd.normalisation,
        },
        ..kd.clone()
    }
}

/// Which agent (0 = teacher, 1 = student) leads iteration `it`'s sampling rollout: the
/// student, unless S3 alternates (`kd.s3_sampling_leader = "alternate"`: the teacher on odd
/// iterations). A frozen teacher (S2, S4) never leads.
fn sampling_leader(kd: &KdConfig, frozen_teacher: bool, it: usize) -> usize {
    let alternate = kd.s3_sampling_leader == SamplingLeader::Alternate;
    if !frozen_teacher && alternate && !it.is_multiple_of(2) {
        0
    } else {
        1
    }
}

/// S2–S4's iteration: rollouts led by the student ([`sampling_leader`]), each learner's KD and
/// CE losses weighted by its λ, one backward pass.
struct KdStep<'a> {
    kd: &'a KdConfig,
    settings: &'a StageSettings,
    dataset: &'a Dataset,
    /// The rollout's agents: the teacher, the student.
    agents: [Agent; 2],
    frozen_teacher: bool,
    /// Per learner, in the learners' order: its L_feat projections (its own into the
    /// partner's width, or for S3's teacher the student's, on the partner's side) and the
    /// learned ability weights (with `Weighting::Learned`).
    proj: Vec<KdProjections>,
    learned: Vec<Option<LearnedWeights>>,
}

/// One rollout of a step's plan: which policy, led by which agent, at what weight.
#[derive(Debug, Clone, Copy)]
struct PlannedRollout {
    policy: Policy,
    leader: usize,
    weight: f64,
}

impl KdStep<'_> {
    /// The plan's rollouts of `episodes` (one shard of the batch), and per rollout the sums of
    /// each learner (at `indices` among the agents) over them.
    /// `decision_lambda`: per planned rollout, MKRW's λ of each decision, shared by every
    /// learner and shard (drawn once per step, [`MkrwDraw::PerDecision`]).
    fn roll_shard(
        &self,
        plan: &[PlannedRollout],
        indices: &[usize],
        episodes: &[&Episode],
        decision_lambda: Option<&[Vec<[f32; 5]>]>,
        rng: &mut ChaCha8Rng,
    ) -> candle::Result<Vec<Vec<RolloutSums>>> {
        let agents = [&self.agents[0], &self.agents[1]];
        let mut per_rollout = Vec::with_capacity(plan.len());
        for (r, planned) in plan.iter().enumerate() {
            let lambda = decision_lambda.map(|tables| &tables[r][..]);
            let opts = RolloutOptions {
                policy: planned.policy,
                max_action_len: self.settings.max_action_len,
                train: true,
                frozen_followers: self.frozen_teacher,
                no_instructions: false,
            };
            let mut accs: Vec<KdAccumulator> = self
                .proj
                .iter()
                .map(|proj| KdAccumulator::new(self.kd, proj, lambda, self.settings.loss_mean_over))
                .collect();
            rollout(
                &agents,
                planned.leader,
                self.dataset,
                episodes,
                opts,
                rng,
                |r| {
                    for (acc, &index) in accs.iter_mut().zip(indices) {
                        acc.add_step(r.t, &r.outputs[index], &r.outputs[1 - index], r.targets)?;
                    }
                    Ok(())
                },
            )?;
            per_rollout.push(accs.into_iter().map(KdAccumulator::into_sums).collect());
        }
        Ok(per_rollout)
    }
}

impl StageStep for KdStep<'_> {
    /// The batch is split into `shards` shards, each rolled out on its own thread (one shard
    /// rolls out on this thread with the run's RNG); each shard's share of every mean is taken
    /// over the whole batch's counts, so the shards' losses add up to the batch's, and their
    /// gradients, back-propagated on as many threads, are summed in shard order.
    fn step(
        &mut self,
        learners: &[Learner],
        batch: &[&Episode],
        it: usize,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<(GradStore, Vec<(String, f64)>)> {
        let (kd, settings) = (self.kd, self.settings);
        let sample_phase = it >= settings.teacher_forcing_only;
        let mut plan = vec![PlannedRollout {
            policy: Policy::Expert,
            leader: 1,
            weight: if sample_phase {
                settings.teacher_forcing_weight
            } else {
                1.0
            },
        }];
        if sample_phase {
            plan.push(PlannedRollout {
                policy: Policy::Sample,
                leader: sampling_leader(kd, self.frozen_teacher, it),
                weight: settings.sample_weight,
            });
        }
        let indices: Vec<usize> = learners.iter().map(|l| l.index).collect();
        // MKRW per decision: one λ per decision of each rollout, drawn here from the run's RNG
        // so that every shard and, in S3, both models weigh a decision alike.
        let decision_lambda: Option<Vec<Vec<[f32; 5]>>> =
            (kd.weighting == Weighting::Mkrw && kd.mkrw_draw == MkrwDraw::PerDecision).then(|| {
                plan.iter()
                    .map(|_| {
                        mkrw_decision_weights(
                            settings.max_action_len,
                            kd.mkrw_k,
                            kd.mkrw_temperature,
                            rng,
                        )
                    })
                    .collect()
            });
        let decision_lambda = decision_lambda.as_deref();
        let parts = split(batch, settings.shards);
        // Per shard, per rollout, per learner: its sums.
        let sums: Vec<Vec<Vec<RolloutSums>>> = if let [episodes] = parts[..] {
            vec![self.roll_shard(&plan, &indices, episodes, decision_lambda, rng)?]
        } else {
            let jobs: Vec<(&[&Episode], u64)> = parts
                .iter()
                .copied()
                .zip(shard_seeds(rng, parts.len()))
                .collect();
            let this = &*self;
            parallel_map(&jobs, |_, &(episodes, seed)| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                this.roll_shard(&plan, &indices, episodes, decision_lambda, &mut rng)
            })
            .into_iter()
            .collect::<candle::Result<_>>()?
        };
        // Per rollout, per learner: the whole batch's counts.
        let counts: Vec<Vec<RolloutCounts>> = (0..plan.len())
            .map(|r| {
                (0..learners.len())
                    .map(|k| RolloutCounts::of(sums.iter().map(|shard| &shard[r][k])))
                    .collect()
            })
            .collect();
        // Per shard, per rollout, per learner: its share of the batch's means.
        let shares: Vec<Vec<Vec<Option<RolloutLoss>>>> = sums
            .iter()
            .map(|shard| {
                shard
                    .iter()
                    .zip(&counts)
                    .map(|(of_rollout, whole)| {
                        of_rollout
                            .iter()
                            .zip(whole)
                            .map(|(part, whole)| part.share(whole))
                            .collect::<candle::Result<Vec<_>>>()
                    })
                    .collect::<candle::Result<Vec<_>>>()
            })
            .collect::<candle::Result<_>>()?;
        // Per rollout, per learner: the batch's means, the shards' shares added in shard order.
        let mut wholes: Vec<Vec<RolloutLoss>> = Vec::with_capacity(plan.len());
        for r in 0..plan.len() {
            let mut of_rollout = Vec::with_capacity(learners.len());
            for k in 0..learners.len() {
                let mut whole: Option<RolloutLoss> = None;
                for share in shares.iter().filter_map(|shard| shard[r][k].as_ref()) {
                    whole = Some(match whole {
                        Some(w) => w.plus(share)?,
                        None => share.clone(),
                    });
                }
                of_rollout
                    .push(whole.ok_or_else(|| anyhow::anyhow!("a rollout made no decision"))?);
            }
            wholes.push(of_rollout);
        }

        // λ per learner over the whole batch, then each shard's part of the losses.
        let mut lambdas = Vec::with_capacity(learners.len());
        for (k, learner) in learners.iter().enumerate() {
            let mine: Vec<(f64, &RolloutLoss)> = plan
                .iter()
                .zip(&wholes)
                .map(|(p, whole)| (kd_rollout_weight(kd, p.weight), &whole[k]))
                .collect();
            lambdas.push(ability_weights(
                kd,
                learner,
                self.learned[k].as_ref(),
                &mine,
                rng,
            )?);
        }
        let mut points: Vec<(String, f64)> = Vec::new();
        let m = lambdas.first().map_or(Ok(0), |l| l.dim(0))?;
        let mut per_learner = vec![(0f64, 0f64, 0f64, vec![0f64; m]); learners.len()];
        let mut parts_loss: Vec<Tensor> = Vec::with_capacity(shares.len());
        for shard in &shares {
            let mut total: Option<Tensor> = None;
            for (k, lambda) in lambdas.iter().enumerate() {
                let (loss_sum, kd_sum, ce_sum, components) = &mut per_learner[k];
                let mut loss: Option<Tensor> = None;
                for (planned, of_rollout) in plan.iter().zip(shard) {
                    let Some(r) = &of_rollout[k] else { continue };
                    let c = rollout_objective(r, lambda, planned.weight, kd, indices[k])?;
                    loss = Some(match loss {
                        Some(l) => (l + &c.total)?,
                        None => c.total,
                    });
                    *kd_sum += c.kd as f64;
                    *ce_sum += c.ce as f64;
                    for (slot, (_, v)) in components.iter_mut().zip(&c.components) {
                        *slot += *v as f64;
                    }
                }
                let Some(loss) = loss else { continue };
                *loss_sum += loss.to_scalar::<f32>()? as f64;
                total = Some(match total {
                    Some(t) => (t + loss)?,
                    None => loss,
                });
            }
            parts_loss.extend(total);
        }
        let mut total_loss = 0f64;
        for part in &parts_loss {
            total_loss += part.to_scalar::<f32>()? as f64;
        }
        for (k, learner) in learners.iter().enumerate() {
            let (loss, kd_sum, ce_sum, components) = &per_learner[k];
            points.push((learner.key("loss"), *loss));
            points.push((learner.key("ce"), *ce_sum));
            points.push((learner.key("kd"), *kd_sum));
            let (mut gamma, mut weight_sum) = (0f64, 0f64);
            for (planned, whole) in plan.iter().zip(&wholes) {
                gamma += planned.weight * whole[k].mean_gamma;
                weight_sum += planned.weight;
            }
            points.push((learner.key("gamma"), gamma / weight_sum.max(1e-12)));
            // λ as reported: per decision, the mean of the first rollout's draws.
            let lambda: Vec<f64> = match decision_lambda {
                Some(tables) => wholes[0][k]
                    .abilities
                    .iter()
                    .map(|(ability, _)| {
                        let rows = &tables[0];
                        let sum: f64 = rows.iter().map(|row| row[ability.index()] as f64).sum();
                        sum / rows.len().max(1) as f64
                    })
                    .collect(),
                None => lambdas[k]
                    .to_vec1::<f32>()?
                    .into_iter()
                    .map(f64::from)
                    .collect(),
            };
            for (i, (ability, _)) in wholes[0][k].abilities.iter().enumerate() {
                points.push((
                    learner.key(&format!("kd/{}", ability.name())),
                    components[i],
                ));
                points.push((
                    learner.key(&format!("lambda/{}", ability.name())),
                    lambda[i],
                ));
            }
        }
        points.push(("loss".to_string(), total_loss));
        // The learners' graphs meet only through detached tensors, so one backward pass per
        // shard gives each optimizer exactly its own model's gradients.
        let stores = parallel_map(&parts_loss, |_, loss| loss.backward())
            .into_iter()
            .collect::<candle::Result<Vec<_>>>()?;
        let mut vars: Vec<Var> = Vec::new();
        for learner in learners {
            vars.extend(learner.vars.iter().cloned());
            if let Some(aux) = &learner.aux {
                vars.extend(named_vars(aux).into_iter().map(|(_, v)| v));
            }
        }
        Ok((sum_grads(stores, &vars)?, points))
    }
}

/// Runs a distillation stage in `dir`; with `resume`, continues the run whose resume
/// checkpoints are there. The outcomes list the teacher first, then the
/// student.
pub(crate) fn run(
    inputs: &DistillInputs,
    kd: &KdConfig,
    run: StageRun<'_>,
    reporter: &mut dyn Reporter,
) -> anyhow::Result<Vec<ModelOutcome>> {
    let StageRun {
        settings,
        dataset,
        dir,
        resume,
    } = run;
    kd.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    let kd = &stage_kd(kd, inputs.mode);
    let dev = Device::Cpu;
    let teacher = load_model(&inputs.teacher)?;
    let (student_agent, student_varmap, student_cfg, student_carried) = match &inputs.student {
        StudentInit::Scratch(cfg) => {
            let (agent, varmap, _) = new_model(cfg, settings.seed, None, dataset)?;
            (agent, varmap, cfg.clone(), None)
        }
        StudentInit::Initialised(cfg, weights) => {
            let (agent, varmap, report) = new_model(cfg, settings.seed, Some(weights), dataset)?;
            if let (Some(report), false) = (&report, resume) {
                reporter.metrics(&init_points(Some(&inputs.student_name), report))?;
            }
            (agent, varmap, cfg.clone(), None)
        }
        StudentInit::Checkpoint(path) => {
            let m = load_model(path)?;
            (m.agent, m.varmap, m.config, Some(m.carried))
        }
    };
    anyhow::ensure!(
        teacher.config.vocab_size == student_cfg.vocab_size
            && teacher.config.feat_dim == student_cfg.feat_dim,
        "teacher {} and student {} read different inputs (vocab {} vs {}, features {} vs {})",
        inputs.teacher_name,
        inputs.student_name,
        teacher.config.vocab_size,
        student_cfg.vocab_size,
        teacher.config.feat_dim,
        student_cfg.feat_dim
    );
    // Validation of the input models (recomputed on resume: greedy and deterministic, so the
    // same numbers; reported only once). When validation runs elsewhere, they are sent as
    // candidates at iteration 0 instead.
    let defer = reporter.validates_elsewhere();
    let validate = |agent: &Agent| -> anyhow::Result<Option<Validation>> {
        if defer {
            return Ok(None);
        }
        validate_splits(
            agent,
            dataset,
            settings.eval_batch_size,
            settings.eval_episodes,
        )
        .map(Some)
    };
    let teacher_before = validate(&teacher.agent)?;
    let student_before = validate(&student_agent)?;
    let frozen_teacher = inputs.mode == Mode::Distill;
    let splits = candidate_splits(dataset);
    if defer && frozen_teacher && !resume && !splits.is_empty() {
        // N.B. the frozen teacher is scored as it entered, as S2/S4 always reported it; the
        // trainer sends the learners.
        reporter.candidate(&inputs.teacher_name, 0, &inputs.teacher, &splits)?;
    }
    if let (false, Some(teacher_before), Some(student_before)) =
        (resume, &teacher_before, &student_before)
    {
        let mut points = validation_points(Some(&inputs.teacher_name), teacher_before, 0);
        points.extend(validation_points(
            Some(&inputs.student_name),
            student_before,
            0,
        ));
        reporter.metrics(&points)?;
    }

    let abilities = kd.enabled_abilities();
    let mut learners = Vec::with_capacity(2);
    let (mut proj, mut learned) = (Vec::with_capacity(2), Vec::with_capacity(2));
    // S3's teacher compares its features with the student's projected ones (the public code)
    // unless it is to learn a projection of its own.
    let teacher_uses_students_projection =
        !frozen_teacher && kd.s3_teacher_features == TeacherFeatures::StudentProjected;
    let mut add_learner = |init: LearnerInit, partner_hidden: usize| -> anyhow::Result<()> {
        let aux = VarMap::new();
        let own_projections = init.index == 1 || !teacher_uses_students_projection;
        let projected: &[Ability] = if own_projections { &abilities } else { &[] };
        proj.push(KdProjections::seeded(
            &aux,
            projected,
            init.cfg.hidden,
            partner_hidden,
            settings.seed ^ (0x6b64_0000 + init.index as u64),
            &dev,
        )?);
        // S3's student continues the projections it learned as S2's (or S4's) student.
        if let (1, Some(carried), S3Projections::Carried) =
            (init.index, &student_carried, kd.s3_projections)
        {
            match adopt_projections(&aux, carried) {
                Ok(n) => tracing::info!(model = %init.name, tensors = n,
                                        "continuing the KD projections of the student's checkpoint"),
                Err(reason) => tracing::warn!(model = %init.name, %reason,
                                              "new KD projections: the checkpoint's do not fit"),
            }
        }
        learned.push(
            (kd.weighting == Weighting::Learned)
                .then(|| {
                    LearnedWeights::new(
                        VarBuilder::from_varmap(&aux, DType::F32, &dev),
                        abilities.len(),
                        kd.mkrw_k,
                    )
                })
                .transpose()?,
        );
        learners.push(Learner::new(
            LearnerInit {
                aux: Some(aux),
                ..init
            },
            settings,
            dir,
        )?);
        Ok(())
    };
    if !frozen_teacher {
        add_learner(
            LearnerInit {
                index: 0,
                metric_model: Some(inputs.teacher_name.clone()),
                name: inputs.teacher_name.clone(),
                cfg: teacher.config.clone(),
                agent: teacher.agent.clone(),
                varmap: teacher.varmap.clone(),
                aux: None,
                from_scratch: false,
                before: teacher_before.clone(),
                enters_trained: true,
            },
            student_cfg.hidden,
        )?;
    }
    add_learner(
        LearnerInit {
            index: 1,
            metric_model: Some(inputs.student_name.clone()),
            name: inputs.student_name.clone(),
            cfg: student_cfg.clone(),
            agent: student_agent.clone(),
            varmap: student_varmap,
            aux: None,
            from_scratch: !matches!(inputs.student, StudentInit::Checkpoint(_)),
            before: student_before,
            enters_trained: true,
        },
        teacher.config.hidden,
    )?;
    if teacher_uses_students_projection {
        proj[0] = proj[1].for_partner();
    }
    let mut step = KdStep {
        kd,
        settings,
        dataset,
        agents: [teacher.agent.clone(), student_agent],
        frozen_teacher,
        proj,
        learned,
    };
    let trained = train(learners, &mut step, run, reporter)?;
    let mut models = Vec::with_capacity(2);
    if frozen_teacher {
        models.push(ModelOutcome {
            name: inputs.teacher_name.clone(),
            trained: false,
            output: inputs.teacher.clone(),
            last: None,
            best_step: Some(0),
            before: teacher_before.clone().unwrap_or_default(),
            after: teacher_before.unwrap_or_default(),
            final_eval: Vec::new(),
        });
    }
    models.extend(trained);
    Ok(models)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scalar(x: &Tensor) -> f64 {
        x.to_scalar::<f32>().unwrap() as f64
    }

    /// A rollout whose text KD term is 0.5, decision KD 2 and cross-entropy 3.
    fn rollout_loss() -> RolloutLoss {
        let s = |v: f32| Tensor::new(v, &Device::Cpu).unwrap();
        RolloutLoss {
            abilities: vec![(Ability::Text, s(0.5)), (Ability::Decision, s(2.0))],
            ce: s(3.0),
            mean_gamma: 1.0,
        }
    }

    /// The paper's L_S2 leaves KD unweighted by the rollout's weight: at w = 0.2, α = 0.5 and
    /// λ = (1, 2): 0.5·(0.5 + 4) + 0.5·0.2·3 = 2.55. The old rule (everything ×w) stays
    /// reachable: 0.2·(0.5·4.5 + 0.5·3) = 0.75.
    #[test]
    fn the_rollout_weight_scales_the_cross_entropy_not_the_kd_terms() {
        let lambda = Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap();
        let mut kd = KdConfig::default();
        let c = rollout_objective(&rollout_loss(), &lambda, 0.2, &kd, 1).unwrap();
        assert!(
            (scalar(&c.total) - 2.55).abs() < 1e-6,
            "{}",
            scalar(&c.total)
        );
        assert!((c.kd as f64 - 4.5).abs() < 1e-6);
        assert!((c.ce as f64 - 0.6).abs() < 1e-6);
        kd.kd_takes_rollout_weight = true;
        let c = rollout_objective(&rollout_loss(), &lambda, 0.2, &kd, 1).unwrap();
        assert!(
            (scalar(&c.total) - 0.75).abs() < 1e-6,
            "{}",
            scalar(&c.total)
        );
        assert!((c.kd as f64 - 0.9).abs() < 1e-6);
        // Teacher forcing alone (w = 1): the two rules agree.
        let c = rollout_objective(&rollout_loss(), &lambda, 1.0, &kd, 1).unwrap();
        assert!((scalar(&c.total) - 3.75).abs() < 1e-6);
    }

    /// The student leads every sampling rollout (the public code); alternating is a setting
    /// and never hands a frozen teacher the lead.
    #[test]
    fn the_student_leads_sampling_unless_s3_alternates() {
        let mut kd = KdConfig::default();
        let leaders = |kd: &KdConfig, frozen| {
            (0..4)
                .map(|it| sampling_leader(kd, frozen, it))
                .collect::<Vec<_>>()
        };
        assert_eq!(leaders(&kd, false), [1, 1, 1, 1]);
        kd.s3_sampling_leader = SamplingLeader::Alternate;
        assert_eq!(leaders(&kd, false), [1, 0, 1, 0]);
        assert_eq!(leaders(&kd, true), [1, 1, 1, 1]);
    }

    /// S3 normalises as S2 does (the paper writes L_S3^T and L_S3^S as L_S2) unless
    /// `s3_normalisation` says otherwise (the public ICoD script's `mean`); S2 and S4 keep
    /// `normalisation` whatever S3's is.
    #[test]
    fn s3_takes_its_own_normalisation_when_set() {
        use crate::kd::KdNormalisation::{Mean, Sum};
        let kd = KdConfig::default();
        let of = |kd: &KdConfig| {
            [Mode::Distill, Mode::CoTrain].map(|mode| stage_kd(kd, mode).normalisation)
        };
        assert_eq!(of(&kd), [Sum, Sum]);
        let kd = KdConfig {
            s3_normalisation: Some(Mean),
            ..kd
        };
        assert_eq!(of(&kd), [Sum, Mean]);
        assert_eq!(
            stage_kd(&kd, Mode::CoTrain).beta,
            kd.beta,
            "nothing else changes"
        );
    }

    /// S3's two balances: the teacher (agent 0) takes α_t when it is set, the student α;
    /// at w = 1, λ = (1, 2): α·4.5 + (1 − α)·3.
    #[test]
    fn s3_teacher_and_student_take_their_own_alpha() {
        let lambda = Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap();
        let kd = KdConfig {
            alpha: 0.5,
            alpha_teacher: Some(0.2),
            ..KdConfig::default()
        };
        let total = |index| {
            scalar(
                &rollout_objective(&rollout_loss(), &lambda, 1.0, &kd, index)
                    .unwrap()
                    .total,
            )
        };
        assert!((total(1) - 3.75).abs() < 1e-6);
        assert!((total(0) - (0.2 * 4.5 + 0.8 * 3.0)).abs() < 1e-6);
        let same = KdConfig {
            alpha_teacher: None,
            ..kd
        };
        let c = rollout_objective(&rollout_loss(), &lambda, 1.0, &same, 0).unwrap();
        assert!((scalar(&c.total) - 3.75).abs() < 1e-6, "absent α_t = α");
    }
}
