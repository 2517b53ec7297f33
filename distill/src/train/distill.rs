//! S2, S3 and S4 of ICoD (Sec. 4.4): one runner for the three distillation stages.
//!
//! - S2 / S4 ([`Mode::Distill`]): the teacher is frozen (evaluation mode, no optimizer) and runs
//!   on the student's own trajectory — same observations, same graph — with its own node
//!   embeddings and [MEM]; the student learns from L_S2 = α·Σ_i λ_i·γ_n·L_i + (1−α)·CE.
//! - S3 ([`Mode::CoTrain`]): both learn with two optimizers, each distilled from the other with
//!   the other's γ (L_S3^T and L_S3^S), both stepping every iteration. The sampling rollout is
//!   led by the student on even iterations and by the teacher on odd ones, so each model sees
//!   the states its own mistakes lead to.
//!
//! A student from scratch (S2, S4) may start with `grounding_iterations` of grounding
//! pre-training, as S1's model does (`train::grounding`), split over `shards` threads;
//! validation waits for them to end. The distillation iterations run on one thread.
//!
//! Each iteration rolls out like S1: a teacher-forcing rollout and (after
//! `teacher_forcing_only` iterations) a sampling rollout, weighted as S1 weighs them. Every
//! model is validated before training; each learner keeps its best checkpoint by SR + SPL on
//! val_unseen (seeded with its score before training, so a stage never hands on a model worse
//! than the one it received) and its last one. Every `resume_every` iterations, and when
//! stopped, each learner writes a resume checkpoint (weights, KD projections, moments, RNG,
//! data cursor, best so far), from which the stage continues exactly.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::{
    assign_vars, load_model, load_resume, save_model, save_resume_with_aux, ResumeState,
};
use super::grounding::grounding_grads;
use super::kd_loss::{KdAccumulator, RolloutLoss};
use super::optim::{AdamW, AdamWConfig};
use super::reporter::{CheckpointKind, MetricPoint, Reporter};
use super::rollout::{rollout, Policy, RolloutOptions};
use super::s1::{named_vars, DataCursor, StageSettings};
use super::stage_dir::StageDir;
use super::validation::{selection_score, summary_points, validate_splits};
use crate::env::{Dataset, Episode};
use crate::eval::Summary;
use crate::kd::{
    combine, equal_weights, grad_adjust_weights, grad_norm, mkrw_weights, KdConfig, KdProjections,
    LearnedWeights, Weighting,
};
use crate::model::{Ability, Agent, AgentConfig};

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

/// What a stage did to one of its models.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ModelOutcome {
    pub name: String,
    /// Whether this stage trained the model (false for a frozen teacher).
    pub trained: bool,
    /// The checkpoint the stage hands on: the best one (or the input, for a frozen teacher).
    pub output: PathBuf,
    /// The last checkpoint of a trained model.
    pub last: Option<PathBuf>,
    /// The iteration of the best checkpoint (0 = before training).
    pub best_step: usize,
    /// Validation before training, per split.
    pub before: Vec<(String, Summary)>,
    /// Validation of `output`, per split.
    pub after: Vec<(String, Summary)>,
}

/// What a distillation stage produced: the teacher first, then the student.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct DistillOutcome {
    pub models: Vec<ModelOutcome>,
}

/// A model that learns in this stage, with its training-only parameters.
struct Learner {
    /// Position in the rollout's agents: 0 = teacher, 1 = student.
    index: usize,
    name: String,
    cfg: AgentConfig,
    agent: Agent,
    varmap: VarMap,
    /// Projections into the partner's width and learned ability weights: trained with the
    /// model, never exported with it.
    aux: VarMap,
    proj: KdProjections,
    learned: Option<LearnedWeights>,
    optimizer: AdamW,
    best_score: f64,
    best_step: usize,
    best_eval: Vec<(String, Summary)>,
    best_path: PathBuf,
    last_path: PathBuf,
    resume_path: PathBuf,
}

impl Learner {
    fn write_resume(
        &self,
        rng: &ChaCha8Rng,
        cursor: &DataCursor,
        step: usize,
    ) -> anyhow::Result<()> {
        let state = ResumeState {
            step,
            rng_seed: rng.get_seed(),
            rng_stream: rng.get_stream(),
            rng_word_pos: rng.get_word_pos(),
            epoch: cursor.epoch,
            cursor: cursor.position,
            best_score: Some(self.best_score),
            best_step: Some(self.best_step),
            extra: Default::default(),
            best_eval: self.best_eval.clone(),
        };
        save_resume_with_aux(
            &self.resume_path,
            &self.varmap,
            Some(&self.aux),
            &self.cfg,
            self.optimizer.state_tensors(),
            &state,
        )?;
        Ok(())
    }

    /// Restores weights, training-only variables, moments and best-so-far from this
    /// learner's resume checkpoint; returns its state.
    fn restore(&mut self) -> anyhow::Result<ResumeState> {
        let path = &self.resume_path;
        let r = load_resume(path)?;
        anyhow::ensure!(
            r.config == self.cfg,
            "{}: the resume checkpoint was written for another model config",
            path.display()
        );
        assign_vars(path, &self.varmap, &r.tensors, "model.")?;
        assign_vars(path, &self.aux, &r.tensors, "aux.")?;
        self.optimizer
            .load_state(&r.optimizer_state(), r.state.step)?;
        self.best_score = r.state.best_score.unwrap_or(self.best_score);
        self.best_step = r.state.best_step.unwrap_or(0);
        self.best_eval = r.state.best_eval.clone();
        if !self.best_path.is_file() {
            // The best checkpoint the resume record names is not here (an upload of it that
            // never got through): forget it rather than hand on a file that does not exist.
            // The stage's final validation then writes a best at the latest.
            tracing::warn!(file = %self.best_path.display(), step = self.best_step,
                           "resuming without the recorded best checkpoint; keeping the next best");
            self.best_score = f64::NEG_INFINITY;
            self.best_step = 0;
            self.best_eval.clear();
        }
        Ok(r.state)
    }
}

fn eval_points(model: &str, eval: &[(String, Summary)], iteration: usize) -> Vec<MetricPoint> {
    eval.iter()
        .flat_map(|(split, s)| summary_points(&format!("{model}/{split}"), s, iteration))
        .collect()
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
    rollouts: &[(f64, &RolloutLoss)],
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<Tensor> {
    let dev = Device::Cpu;
    let m = rollouts.first().map_or(0, |(_, r)| r.abilities.len());
    let values = match kd.weighting {
        Weighting::Mkrw => mkrw_weights(m, kd.mkrw_k, kd.mkrw_temperature, rng),
        Weighting::Equal => equal_weights(m),
        Weighting::Learned => {
            let learned = learner.learned.as_ref().expect("built for `learned`");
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

/// Whether `out_dir` holds a resume checkpoint of every model that learns in this stage.
pub fn can_resume(inputs: &DistillInputs, out_dir: &Path) -> bool {
    let dir = StageDir::new(out_dir);
    let file = |name: &str| dir.existing_resume(name).is_some();
    file(&inputs.student_name) && (inputs.mode == Mode::Distill || file(&inputs.teacher_name))
}

/// Runs a distillation stage, writing checkpoints into `out_dir`. With `resume`, continues the
/// run whose resume checkpoints are in `out_dir` (see [`can_resume`]): the same iterations,
/// batches and random draws as an uninterrupted run.
pub fn run_distill(
    inputs: &DistillInputs,
    settings: &StageSettings,
    kd: &KdConfig,
    dataset: &Dataset,
    out_dir: &Path,
    resume: bool,
    reporter: &mut dyn Reporter,
) -> anyhow::Result<DistillOutcome> {
    kd.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let dir = StageDir::new(out_dir);
    let train = dataset.split("train")?;
    anyhow::ensure!(!train.is_empty(), "the train split is empty");
    let dev = Device::Cpu;
    let teacher = load_model(&inputs.teacher)?;
    let (student_agent, student_varmap, student_cfg) = match &inputs.student {
        StudentInit::Scratch(cfg) => {
            let (agent, varmap) = Agent::build(cfg, settings.seed, &dev)?;
            (agent, varmap, cfg.clone())
        }
        StudentInit::Checkpoint(path) => {
            let m = load_model(path)?;
            (m.agent, m.varmap, m.config)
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
    let vocab_json = (!dataset.uses_encodings()).then(|| dataset.vocab().to_json());

    anyhow::ensure!(
        !resume || can_resume(inputs, out_dir),
        "{}: no resume checkpoint for every learning model",
        out_dir.display()
    );

    // Validation of the input models (recomputed on resume: greedy and deterministic, so the
    // same numbers; reported only once).
    let teacher_before = validate_splits(
        &teacher.agent,
        dataset,
        settings.eval_batch_size,
        settings.eval_episodes,
    )?;
    let student_before = validate_splits(
        &student_agent,
        dataset,
        settings.eval_batch_size,
        settings.eval_episodes,
    )?;
    if !resume {
        let mut points = eval_points(&inputs.teacher_name, &teacher_before, 0);
        points.extend(eval_points(&inputs.student_name, &student_before, 0));
        reporter.metrics(&points)?;
    }

    let abilities = kd.enabled_abilities();
    let make_learner = |index: usize,
                        name: &str,
                        agent: Agent,
                        varmap: VarMap,
                        cfg: AgentConfig,
                        partner_hidden: usize,
                        before: &[(String, Summary)]|
     -> anyhow::Result<Learner> {
        let aux = VarMap::new();
        let proj = KdProjections::seeded(
            &aux,
            &abilities,
            cfg.hidden,
            partner_hidden,
            settings.seed ^ (0x6b64_0000 + index as u64),
            &dev,
        )?;
        let learned = (kd.weighting == Weighting::Learned)
            .then(|| {
                LearnedWeights::new(
                    VarBuilder::from_varmap(&aux, DType::F32, &dev),
                    abilities.len(),
                    kd.mkrw_k,
                )
            })
            .transpose()?;
        let mut vars = named_vars(&varmap);
        vars.extend(named_vars(&aux));
        let optimizer = AdamW::new(vars, AdamWConfig::from_stage(settings))?;
        let best_path = dir.checkpoint(name, CheckpointKind::Best);
        if !resume {
            save_model(&best_path, &varmap, &cfg, vocab_json.as_deref())?;
        }
        Ok(Learner {
            index,
            name: name.to_string(),
            cfg,
            agent,
            varmap,
            aux,
            proj,
            learned,
            optimizer,
            // 0 when nothing is validated: the model before training then stays the best.
            best_score: selection_score(before).unwrap_or(0.0),
            best_step: 0,
            best_eval: before.to_vec(),
            best_path,
            last_path: dir.checkpoint(name, CheckpointKind::Last),
            resume_path: dir.checkpoint(name, CheckpointKind::Resume),
        })
    };
    let teacher_hidden = teacher.config.hidden;
    let mut learners = Vec::with_capacity(2);
    let frozen_teacher = inputs.mode == Mode::Distill;
    let teacher_agent = if frozen_teacher {
        teacher.agent.clone()
    } else {
        learners.push(make_learner(
            0,
            &inputs.teacher_name,
            teacher.agent.clone(),
            teacher.varmap.clone(),
            teacher.config.clone(),
            student_cfg.hidden,
            &teacher_before,
        )?);
        teacher.agent.clone()
    };
    learners.push(make_learner(
        1,
        &inputs.student_name,
        student_agent.clone(),
        student_varmap,
        student_cfg.clone(),
        teacher_hidden,
        &student_before,
    )?);
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mut cursor = DataCursor::new(settings.seed, train.len(), 0, 0);
    let mut start = 0;
    if resume {
        let mut states = Vec::with_capacity(learners.len());
        for l in &mut learners {
            states.push(l.restore()?);
        }
        let s = &states[0];
        anyhow::ensure!(
            states
                .iter()
                .all(|x| x.step == s.step && x.rng_seed == s.rng_seed),
            "{}: the resume checkpoints of this stage are from different iterations",
            out_dir.display()
        );
        rng = ChaCha8Rng::from_seed(s.rng_seed);
        rng.set_stream(s.rng_stream);
        rng.set_word_pos(s.rng_word_pos);
        cursor = DataCursor::new(settings.seed, train.len(), s.epoch, s.cursor);
        start = s.step;
    } else {
        for l in &learners {
            reporter.checkpoint(&l.name, CheckpointKind::Best, 0, &l.best_path)?;
        }
    }

    anyhow::ensure!(
        settings.grounding_iterations == 0
            || (inputs.mode == Mode::Distill && matches!(inputs.student, StudentInit::Scratch(_))),
        "grounding_iterations: only a student trained from scratch (S2, S4) pre-trains grounding"
    );
    let agents = [&teacher_agent, &student_agent];
    // What grounding trains: the student's own variables (not its KD projections).
    let student_vars: Vec<Var> = named_vars(&learners.last().expect("the student learns").varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect();
    for it in start..settings.iterations {
        if reporter.should_stop() {
            for l in &learners {
                l.write_resume(&rng, &cursor, it)?;
                reporter.checkpoint(&l.name, CheckpointKind::Resume, it, &l.resume_path)?;
            }
            anyhow::bail!("stopped at iteration {it} of {}", settings.iterations);
        }
        if it < settings.grounding_iterations {
            // Grounding pre-training of the student, as in S1 (`train::grounding`).
            let batch: Vec<&Episode> = cursor
                .next_batch(settings.grounding_batch_size)
                .into_iter()
                .map(|i| &train[i])
                .collect();
            let student = learners.last_mut().expect("the student learns");
            let g = grounding_grads(
                &student.agent,
                &student_vars,
                dataset,
                &batch,
                settings.shards,
                &mut rng,
            )?;
            let info = student.optimizer.step_with(&g.grads)?;
            let step = it + 1;
            let n = &student.name;
            let points = MetricPoint::at(
                step,
                [
                    (format!("{n}/loss/grounding"), g.loss),
                    (format!("{n}/grounding/accuracy"), g.accuracy),
                    (format!("{n}/grad_norm"), info.grad_norm),
                    (format!("{n}/lr"), info.lr),
                ],
            );
            reporter.metrics(&points)?;
            reporter.progress(step, settings.iterations);
            if step == settings.grounding_iterations {
                super::memory::release_free_memory();
            }
            if settings.resume_every > 0 && step % settings.resume_every == 0 {
                for l in &learners {
                    l.write_resume(&rng, &cursor, step)?;
                    reporter.checkpoint(&l.name, CheckpointKind::Resume, step, &l.resume_path)?;
                }
            }
            continue;
        }
        let batch: Vec<&Episode> = cursor
            .next_batch(settings.batch_size)
            .into_iter()
            .map(|i| &train[i])
            .collect();
        let sample_phase = it >= settings.teacher_forcing_only;
        let mut plan = vec![(Policy::Expert, 1usize)];
        if sample_phase {
            let leader = if frozen_teacher || it % 2 == 0 { 1 } else { 0 };
            plan.push((Policy::Sample, leader));
        }
        // Per rollout, per learner: its loss terms.
        let mut per_rollout: Vec<(f64, Vec<RolloutLoss>)> = Vec::with_capacity(plan.len());
        for (policy, leader) in plan {
            let weight = match (policy, sample_phase) {
                (Policy::Expert, false) => 1.0,
                (Policy::Expert, true) => settings.teacher_forcing_weight,
                _ => settings.sample_weight,
            };
            let opts = RolloutOptions {
                policy,
                max_action_len: settings.max_action_len,
                train: true,
                frozen_followers: frozen_teacher,
                no_instructions: false,
            };
            let mut accs: Vec<KdAccumulator> = learners
                .iter()
                .map(|l| KdAccumulator::new(kd, &l.proj))
                .collect();
            rollout(&agents, leader, dataset, &batch, opts, &mut rng, |r| {
                for (acc, l) in accs.iter_mut().zip(&learners) {
                    let me = &r.outputs[l.index];
                    let partner = &r.outputs[1 - l.index];
                    acc.add_step(r.t, me, partner, r.targets)?;
                }
                Ok(())
            })?;
            let mut losses = Vec::with_capacity(accs.len());
            for acc in accs {
                losses.push(acc.finish()?.context("a rollout made no decision")?);
            }
            per_rollout.push((weight, losses));
        }

        // λ per learner, then the losses.
        let step = it + 1;
        let mut points: Vec<(String, f64)> = Vec::new();
        let mut total: Option<Tensor> = None;
        for (k, learner) in learners.iter().enumerate() {
            let mine: Vec<(f64, &RolloutLoss)> =
                per_rollout.iter().map(|(w, ls)| (*w, &ls[k])).collect();
            let lambda = ability_weights(kd, learner, &mine, &mut rng)?;
            let mut loss: Option<Tensor> = None;
            let (mut kd_sum, mut ce_sum, mut gamma) = (0f64, 0f64, 0f64);
            let mut components = vec![0f64; lambda.dim(0)?];
            for (w, r) in &mine {
                let ones = Tensor::ones(1, DType::F32, &dev)?;
                let per: Vec<(Ability, Tensor)> = r
                    .abilities
                    .iter()
                    .map(|(a, t)| Ok((*a, t.reshape(1)?)))
                    .collect::<candle::Result<_>>()?;
                let c = combine(&per, &lambda, &ones, &r.ce, kd.alpha)?;
                let term = (&c.total * *w)?;
                loss = Some(match loss {
                    Some(l) => (l + term)?,
                    None => term,
                });
                kd_sum += w * c.kd as f64;
                ce_sum += w * c.ce as f64;
                gamma += w * r.mean_gamma;
                for (slot, (_, v)) in components.iter_mut().zip(&c.components) {
                    *slot += w * *v as f64;
                }
            }
            let loss = loss.expect("at least one rollout");
            let n = &learner.name;
            points.push((format!("{n}/loss"), loss.to_scalar::<f32>()? as f64));
            points.push((format!("{n}/ce"), ce_sum));
            points.push((format!("{n}/kd"), kd_sum));
            let weight_sum: f64 = mine.iter().map(|(w, _)| w).sum();
            points.push((format!("{n}/gamma"), gamma / weight_sum.max(1e-12)));
            let lambda = lambda.to_vec1::<f32>()?;
            for (i, (ability, _)) in mine[0].1.abilities.iter().enumerate() {
                points.push((format!("{n}/kd/{}", ability.name()), components[i]));
                points.push((format!("{n}/lambda/{}", ability.name()), lambda[i] as f64));
            }
            total = Some(match total {
                Some(t) => (t + loss)?,
                None => loss,
            });
        }
        let total = total.expect("at least one learner");
        points.push(("loss".to_string(), total.to_scalar::<f32>()? as f64));
        // The learners' graphs meet only through detached tensors, so one backward pass gives
        // each optimizer exactly its own model's gradients.
        let grads = total.backward()?;
        for learner in &mut learners {
            let info = learner.optimizer.step_with(&grads)?;
            points.push((format!("{}/grad_norm", learner.name), info.grad_norm));
            points.push((format!("{}/lr", learner.name), info.lr));
        }
        let mut points = MetricPoint::at(step, points);
        if step % settings.eval_every.max(1) == 0 || step == settings.iterations {
            for learner in &mut learners {
                let eval = validate_splits(
                    &learner.agent,
                    dataset,
                    settings.eval_batch_size,
                    settings.eval_episodes,
                )?;
                points.extend(eval_points(&learner.name, &eval, step));
                let s = selection_score(&eval).unwrap_or(0.0);
                if s > learner.best_score {
                    learner.best_score = s;
                    learner.best_step = step;
                    learner.best_eval = eval;
                    save_model(
                        &learner.best_path,
                        &learner.varmap,
                        &learner.cfg,
                        vocab_json.as_deref(),
                    )?;
                    reporter.checkpoint(
                        &learner.name,
                        CheckpointKind::Best,
                        step,
                        &learner.best_path,
                    )?;
                }
            }
        }
        reporter.metrics(&points)?;
        reporter.progress(step, settings.iterations);
        if settings.resume_every > 0
            && step % settings.resume_every == 0
            && step < settings.iterations
        {
            for l in &learners {
                l.write_resume(&rng, &cursor, step)?;
                reporter.checkpoint(&l.name, CheckpointKind::Resume, step, &l.resume_path)?;
            }
        }
    }

    let mut models = Vec::with_capacity(2);
    if frozen_teacher {
        models.push(ModelOutcome {
            name: inputs.teacher_name.clone(),
            trained: false,
            output: inputs.teacher.clone(),
            last: None,
            best_step: 0,
            before: teacher_before.clone(),
            after: teacher_before.clone(),
        });
    }
    for learner in &learners {
        save_model(
            &learner.last_path,
            &learner.varmap,
            &learner.cfg,
            vocab_json.as_deref(),
        )?;
        reporter.checkpoint(
            &learner.name,
            CheckpointKind::Last,
            settings.iterations,
            &learner.last_path,
        )?;
        models.push(ModelOutcome {
            name: learner.name.clone(),
            trained: true,
            output: learner.best_path.clone(),
            last: Some(learner.last_path.clone()),
            best_step: learner.best_step,
            before: if learner.index == 0 {
                teacher_before.clone()
            } else {
                student_before.clone()
            },
            after: learner.best_eval.clone(),
        });
    }
    Ok(DistillOutcome { models })
}
