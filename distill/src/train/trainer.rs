//! The one training loop of every stage (issue 16): stop → resume, grounding pre-training, the
//! stage's own step, validation, best tracking and the final save, written once. A stage kind
//! plugs in as a `StageStep`: S1's imitation learning (`train::s1`), S2–S4's distillation
//! (`train::distill`) — the paper's own split of ICoD into stages with one shape (Sec. 4.4).
//!
//! Every `resume_every` iterations, and when stopped, each learner writes a resume checkpoint
//! (weights, training-only variables, moments, RNG, data cursor, best so far) from which the
//! stage continues exactly: the same iterations, batches and random draws as an uninterrupted
//! run.

use std::path::PathBuf;

use candle::backprop::GradStore;
use candle::Var;
use candle_nn::VarMap;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::checkpoint::{
    assign_vars, load_resume, save_model_carrying, save_resume_with_aux, ResumeState,
};
use super::grounding::grounding_grads;
use super::optim::{AdamW, AdamWConfig};
use super::reporter::{CheckpointKind, MetricPoint, Reporter};
use super::stage_dir::StageDir;
use super::validation::{
    candidate_splits, selection_score, summary_points, validate_splits, Validation,
};
use crate::env::{Dataset, Episode};
use crate::model::{Agent, AgentConfig};
use icod_api::metric::MetricKey;
use icod_api::spec::{SelectionMetric, StageSettings};

/// The variables of a VarMap with their names.
pub fn named_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().expect("varmap lock");
    data.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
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

/// What a stage did to one of its models.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ModelOutcome {
    pub name: String,
    /// Whether this stage trained the model (false for a frozen teacher).
    pub trained: bool,
    /// The checkpoint the stage hands on: the best one, else the last (or the input, for a
    /// frozen teacher).
    pub output: PathBuf,
    /// The last checkpoint of a trained model.
    pub last: Option<PathBuf>,
    /// The iteration of the best checkpoint (0 = as the model entered the stage); `None` when
    /// the stage kept no best one and hands on the last.
    pub best_step: Option<usize>,
    /// Validation before training, per split (empty for a model new in the stage).
    pub before: Validation,
    /// Validation of `output`, per split.
    pub after: Validation,
    /// The stage's last validation of a trained model.
    #[serde(default)]
    pub final_eval: Validation,
}

/// The best checkpoint so far of one learner, by [`selection_score`] — the one rule of every
/// stage.
#[derive(Debug, Clone, Default)]
pub(crate) struct Best {
    pub score: Option<f64>,
    /// The iteration it was validated at (0 = the model as it entered the stage).
    pub step: Option<usize>,
    pub eval: Validation,
    /// The stage's `select_by`.
    pub metric: SelectionMetric,
}

impl Best {
    /// The model as it entered the stage, validated: a stage never hands on a model worse than
    /// the one it received. 0 when nothing was validated, so that model then stays the best.
    pub fn entering(before: &Validation, metric: SelectionMetric) -> Self {
        Best {
            score: Some(selection_score(before, metric).unwrap_or(0.0)),
            step: Some(0),
            eval: before.clone(),
            metric,
        }
    }

    /// Nothing validated yet: the first validation becomes the best.
    pub fn unscored(metric: SelectionMetric) -> Self {
        Best {
            metric,
            ..Best::default()
        }
    }

    /// Records `eval` at `step` if it scores higher than the best so far; whether it did.
    fn offer(&mut self, step: usize, eval: &Validation) -> bool {
        let Some(score) = selection_score(eval, self.metric) else {
            return false;
        };
        if self.score.is_some_and(|b| score <= b) {
            return false;
        }
        *self = Best {
            score: Some(score),
            step: Some(step),
            eval: eval.clone(),
            metric: self.metric,
        };
        true
    }
}

/// A model that learns in a stage, with its optimizer and what the loop tracks of it.
pub(crate) struct Learner {
    /// Position among the rollout's agents: 0 = teacher, 1 = student.
    pub index: usize,
    pub name: String,
    /// The model its metric keys name ([`MetricKey`]): `None` for S1's one model, which
    /// reports without a model, the name in S2–S4.
    pub metric_model: Option<String>,
    pub cfg: AgentConfig,
    pub agent: Agent,
    pub varmap: VarMap,
    /// The model's own variables (not `aux`): what grounding trains.
    pub vars: Vec<Var>,
    /// Training-only variables (KD projections, learned weights): saved in resume checkpoints;
    /// the KD projections also ride along in the model's best and last checkpoints, for S3.
    pub aux: Option<VarMap>,
    pub optimizer: AdamW,
    /// New in this stage (S1's model, S2/S4's student): only such a model pre-trains grounding.
    pub from_scratch: bool,
    /// Validation before training, for models that enter the stage validated (S2–S4).
    pub before: Option<Validation>,
    /// Whether the model enters trained and is scored as it entered: validated then (`before`),
    /// or, when validation runs elsewhere, a candidate at iteration 0.
    pub enters_trained: bool,
    pub best: Best,
    /// The latest validation.
    pub last_eval: Validation,
    best_path: PathBuf,
    last_path: PathBuf,
    resume_path: PathBuf,
}

/// How a [`Learner`] is made: which model, from where, with what.
pub(crate) struct LearnerInit {
    pub index: usize,
    pub name: String,
    pub metric_model: Option<String>,
    pub cfg: AgentConfig,
    pub agent: Agent,
    pub varmap: VarMap,
    pub aux: Option<VarMap>,
    pub from_scratch: bool,
    /// Its validation as it entered; `None` for a new model, or when validation runs
    /// elsewhere (`Reporter::validates_elsewhere`).
    pub before: Option<Validation>,
    /// See [`Learner::enters_trained`].
    pub enters_trained: bool,
}

impl Learner {
    pub fn new(
        init: LearnerInit,
        settings: &StageSettings,
        dir: &StageDir,
    ) -> candle::Result<Self> {
        let vars: Vec<Var> = named_vars(&init.varmap)
            .into_iter()
            .map(|(_, v)| v)
            .collect();
        let mut optimized = named_vars(&init.varmap);
        if let Some(aux) = &init.aux {
            optimized.extend(named_vars(aux));
        }
        // N.B. the shards' threads are idle during the step: the update may use them.
        let optimizer =
            AdamW::new(optimized, AdamWConfig::from_stage(settings))?.with_threads(settings.shards);
        let metric = settings.select_by;
        let best = match &init.before {
            Some(before) => Best::entering(before, metric),
            None => Best::unscored(metric),
        };
        Ok(Learner {
            index: init.index,
            best_path: dir.checkpoint(&init.name, CheckpointKind::Best),
            last_path: dir.checkpoint(&init.name, CheckpointKind::Last),
            resume_path: dir.checkpoint(&init.name, CheckpointKind::Resume),
            name: init.name,
            metric_model: init.metric_model,
            cfg: init.cfg,
            agent: init.agent,
            varmap: init.varmap,
            vars,
            aux: init.aux,
            optimizer,
            from_scratch: init.from_scratch,
            before: init.before,
            enters_trained: init.enters_trained,
            best,
            last_eval: Vec::new(),
        })
    }

    /// This learner's name for a metric key.
    pub fn key(&self, key: &str) -> String {
        MetricKey::training(self.metric_model.as_deref(), key).to_string()
    }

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
            best_score: self.best.score,
            best_step: self.best.step,
            extra: Default::default(),
            best_eval: self.best.eval.clone(),
        };
        save_resume_with_aux(
            &self.resume_path,
            &self.varmap,
            self.aux.as_ref(),
            &self.cfg,
            self.optimizer.state_tensors(),
            &state,
        )?;
        Ok(())
    }

    /// Restores weights, training-only variables, moments and best-so-far from this learner's
    /// resume checkpoint; returns its state.
    fn restore(&mut self) -> anyhow::Result<ResumeState> {
        let path = &self.resume_path;
        let r = load_resume(path)?;
        anyhow::ensure!(
            r.config == self.cfg,
            "{}: the resume checkpoint was written for another model config",
            path.display()
        );
        assign_vars(path, &self.varmap, &r.tensors, "model.")?;
        if let Some(aux) = &self.aux {
            assign_vars(path, aux, &r.tensors, "aux.")?;
        }
        self.optimizer
            .load_state(&r.optimizer_state(), r.state.step)?;
        self.best = Best {
            score: r.state.best_score.or(self.best.score),
            step: r.state.best_step,
            eval: r.state.best_eval.clone(),
            metric: self.best.metric,
        };
        if self.best.step.is_some() && !self.best_path.is_file() {
            // The best checkpoint the resume record names is not here (an upload of it that
            // never got through): forget it rather than hand on a file that does not exist.
            // The next validation writes a new best.
            tracing::warn!(file = %self.best_path.display(), step = ?self.best.step,
                           "resuming without the recorded best checkpoint; keeping the next best");
            self.best = Best::unscored(self.best.metric);
        }
        Ok(r.state)
    }

    /// Writes the model as it is now and hands it to the reporter as a candidate at
    /// `iteration`, to be scored on `splits` elsewhere.
    fn send_candidate(
        &self,
        dir: &StageDir,
        iteration: usize,
        splits: &[String],
        vocab_json: Option<&str>,
        reporter: &mut dyn Reporter,
    ) -> anyhow::Result<()> {
        let path = dir.candidate(&self.name);
        save_model_carrying(
            &path,
            &self.varmap,
            self.aux.as_ref(),
            &self.cfg,
            vocab_json,
        )?;
        reporter.candidate(&self.name, iteration, &path, splits)
    }

    fn save_best(&self, vocab_json: Option<&str>) -> anyhow::Result<()> {
        save_model_carrying(
            &self.best_path,
            &self.varmap,
            self.aux.as_ref(),
            &self.cfg,
            vocab_json,
        )?;
        Ok(())
    }

    /// What the stage did to this model: it hands on its best checkpoint, else its last.
    pub fn outcome(&self) -> ModelOutcome {
        let (output, after) = if self.best.step.is_some() {
            (self.best_path.clone(), self.best.eval.clone())
        } else {
            (self.last_path.clone(), self.last_eval.clone())
        };
        ModelOutcome {
            name: self.name.clone(),
            trained: true,
            output,
            last: Some(self.last_path.clone()),
            best_step: self.best.step,
            before: self.before.clone().unwrap_or_default(),
            after,
            final_eval: self.last_eval.clone(),
        }
    }
}

/// One iteration of a stage kind after grounding: the loss of `batch` for every learner, its
/// gradients (one store; each learner's optimizer takes its own variables from it) and the
/// loss terms to report. The loop adds each learner's gradient norm and learning rate.
pub(crate) trait StageStep {
    fn step(
        &mut self,
        learners: &[Learner],
        batch: &[&Episode],
        iteration: usize,
        rng: &mut ChaCha8Rng,
    ) -> anyhow::Result<(GradStore, Vec<(String, f64)>)>;
}

/// A validation's points, keyed `[{model}/]{split}/{metric}`.
pub(crate) fn validation_points(
    model: Option<&str>,
    eval: &Validation,
    iteration: usize,
) -> Vec<MetricPoint> {
    eval.iter()
        .flat_map(|(split, s)| summary_points(model, split, s, iteration))
        .collect()
}

/// Where and how a stage runs: its settings and data, its directory, and whether it continues
/// from the resume checkpoints there.
#[derive(Clone, Copy)]
pub(crate) struct StageRun<'a> {
    pub settings: &'a StageSettings,
    pub dataset: &'a Dataset,
    pub dir: &'a StageDir,
    pub resume: bool,
}

/// Runs `settings.iterations` iterations of `step` over `learners`, from the resume
/// checkpoints in `dir` when `resume`; writes every learner's last checkpoint and returns
/// their outcomes.
pub(crate) fn train(
    mut learners: Vec<Learner>,
    step: &mut dyn StageStep,
    run: StageRun<'_>,
    reporter: &mut dyn Reporter,
) -> anyhow::Result<Vec<ModelOutcome>> {
    let StageRun {
        settings,
        dataset,
        dir,
        resume,
    } = run;
    let train = dataset.split("train")?;
    anyhow::ensure!(!train.is_empty(), "the train split is empty");
    anyhow::ensure!(!learners.is_empty(), "a stage trains at least one model");
    anyhow::ensure!(
        settings.grounding_iterations == 0 || learners.last().is_some_and(|l| l.from_scratch),
        "grounding_iterations: only a student trained from scratch (S2, S4) pre-trains grounding"
    );
    let vocab_json = dataset.tokenizer_record();
    let vocab_json = vocab_json.as_deref();
    // Validation elsewhere (issue 19): the splits a candidate is to be scored on (none: a
    // dataset without validation splits validates nothing either way).
    let candidate_splits = reporter
        .validates_elsewhere()
        .then(|| candidate_splits(dataset))
        .filter(|s| !s.is_empty());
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
            dir.path().display()
        );
        rng = ChaCha8Rng::from_seed(s.rng_seed);
        rng.set_stream(s.rng_stream);
        rng.set_word_pos(s.rng_word_pos);
        cursor = DataCursor::new(settings.seed, train.len(), s.epoch, s.cursor);
        start = s.step;
    } else if let Some(splits) = candidate_splits.as_deref() {
        for l in learners.iter().filter(|l| l.enters_trained) {
            l.send_candidate(dir, 0, splits, vocab_json, reporter)?;
        }
    } else {
        for l in learners.iter().filter(|l| l.best.step.is_some()) {
            l.save_best(vocab_json)?;
            reporter.checkpoint(&l.name, CheckpointKind::Best, 0, &l.best_path)?;
        }
    }
    let write_resumes = |learners: &[Learner],
                         rng: &ChaCha8Rng,
                         cursor: &DataCursor,
                         step: usize,
                         reporter: &mut dyn Reporter|
     -> anyhow::Result<()> {
        for l in learners {
            l.write_resume(rng, cursor, step)?;
            reporter.checkpoint(&l.name, CheckpointKind::Resume, step, &l.resume_path)?;
        }
        Ok(())
    };
    let batch_of = |cursor: &mut DataCursor, size: usize| -> Vec<&Episode> {
        cursor
            .next_batch(size)
            .into_iter()
            .map(|i| &train[i])
            .collect()
    };

    for it in start..settings.iterations {
        if reporter.should_stop() {
            write_resumes(&learners, &rng, &cursor, it, reporter)?;
            anyhow::bail!("stopped at iteration {it} of {}", settings.iterations);
        }
        let step_no = it + 1;
        if it < settings.grounding_iterations {
            // Grounding pre-training of the model new in this stage (`train::grounding`).
            let batch = batch_of(&mut cursor, settings.grounding_batch_size);
            let student = learners.last_mut().expect("checked above");
            let g = grounding_grads(
                &student.agent,
                &student.vars,
                dataset,
                &batch,
                settings.shards,
                &mut rng,
            )?;
            let info = student.optimizer.step_with(&g.grads)?;
            let points = MetricPoint::at(
                step_no,
                [
                    (student.key("loss/grounding"), g.loss),
                    (student.key("grounding/accuracy"), g.accuracy),
                    (student.key("grad_norm"), info.grad_norm),
                    (student.key("lr"), info.lr),
                ],
            );
            reporter.metrics(&points)?;
            reporter.progress(step_no, settings.iterations);
            if step_no == settings.grounding_iterations {
                super::memory::release_free_memory();
            }
            if settings.resume_every > 0 && step_no % settings.resume_every == 0 {
                write_resumes(&learners, &rng, &cursor, step_no, reporter)?;
            }
            continue;
        }
        let batch = batch_of(&mut cursor, settings.batch_size);
        let (grads, mut points) = step.step(&learners, &batch, it, &mut rng)?;
        for l in &mut learners {
            let info = l.optimizer.step_with(&grads)?;
            points.push((l.key("grad_norm"), info.grad_norm));
            points.push((l.key("lr"), info.lr));
        }
        let mut points = MetricPoint::at(step_no, points);
        let validation_point =
            step_no % settings.eval_every.max(1) == 0 || step_no == settings.iterations;
        if let (true, Some(splits)) = (validation_point, candidate_splits.as_deref()) {
            for l in &learners {
                l.send_candidate(dir, step_no, splits, vocab_json, reporter)?;
            }
        } else if validation_point {
            for l in &mut learners {
                let eval = validate_splits(
                    &l.agent,
                    dataset,
                    settings.eval_batch_size,
                    settings.eval_episodes,
                )?;
                points.extend(validation_points(l.metric_model.as_deref(), &eval, step_no));
                if l.best.offer(step_no, &eval) {
                    l.save_best(vocab_json)?;
                    reporter.checkpoint(&l.name, CheckpointKind::Best, step_no, &l.best_path)?;
                }
                l.last_eval = eval;
            }
        }
        reporter.metrics(&points)?;
        reporter.progress(step_no, settings.iterations);
        if settings.resume_every > 0
            && step_no % settings.resume_every == 0
            && step_no < settings.iterations
        {
            write_resumes(&learners, &rng, &cursor, step_no, reporter)?;
        }
    }
    for l in &learners {
        save_model_carrying(&l.last_path, &l.varmap, l.aux.as_ref(), &l.cfg, vocab_json)?;
        reporter.checkpoint(
            &l.name,
            CheckpointKind::Last,
            settings.iterations,
            &l.last_path,
        )?;
    }
    Ok(learners.iter().map(Learner::outcome).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::validation::tests::summary;

    fn eval(split: &str, sr: f64, spl: f64) -> Validation {
        vec![(split.to_string(), summary(sr, spl))]
    }

    #[test]
    fn best_keeps_the_first_highest_score_and_ignores_unscored_validations() {
        let mut best = Best::default();
        assert!(!best.offer(1, &Vec::new()), "nothing validated, no best");
        assert!(best.offer(2, &eval("val_unseen", 0.25, 0.25)));
        assert!(
            !best.offer(3, &eval("val_unseen", 0.25, 0.25)),
            "a tie keeps the first"
        );
        assert!(best.offer(4, &eval("val_unseen", 0.5, 0.25)));
        assert!(!best.offer(5, &eval("val_unseen", 0.125, 0.0)));
        assert_eq!((best.score, best.step), (Some(0.75), Some(4)));
    }

    #[test]
    fn a_model_entering_validated_is_the_best_until_beaten() {
        let before = eval("val_seen", 0.5, 0.25);
        let mut best = Best::entering(&before, SelectionMetric::SrSpl);
        assert_eq!((best.score, best.step), (Some(0.75), Some(0)));
        assert!(!best.offer(1, &eval("val_seen", 0.5, 0.125)));
        assert!(best.offer(2, &eval("val_seen", 0.5, 0.5)));
        // Entering without any validation split: 0, so any later positive score wins.
        let best = Best::entering(&Vec::new(), SelectionMetric::SrSpl);
        assert_eq!(best.score, Some(0.0));
    }
}
