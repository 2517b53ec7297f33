//! `icod bench train SPEC`: training speed of every stage of a chain on this CPU.
//!
//! Each stage of the chain's plan runs its real runner (S1, or the S2/S3/S4 runner) for a few
//! iterations on the spec's dataset, from freshly initialised models of the spec's configs,
//! once per phase the stage's settings use: grounding pre-training, teacher forcing alone, and
//! teacher forcing with a sampling rollout, which differ several-fold in cost. Validation is
//! cut to one episode and the clock runs from the first iteration's progress report to the one
//! before the last, so set-up and the final validation are not counted. Each row also gives
//! the process's peak resident memory during that run (the peak is reset before each).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle::Device;
use clap::Args;
use icod_api::spec::StageSettings;
use icod_distill::model::Agent;
use icod_distill::train::checkpoint::save_model;
use icod_distill::train::data::open_dataset;
use icod_distill::train::memory::{peak_rss_mib, reset_peak_rss};
use icod_distill::train::{run_stage, CheckpointKind, MetricPoint, Reporter, StageInputs};
use serde::Serialize;

use super::common::{cache_dir, read_spec};

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// The chain spec (TOML).
    spec: PathBuf,
    /// Iterations timed per stage (one more runs untimed first).
    #[arg(long, default_value_t = 8)]
    iterations: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// A phase of a stage's iterations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Grounding,
    TeacherForcing,
    Sampling,
}

impl Phase {
    fn as_str(self) -> &'static str {
        match self {
            Phase::Grounding => "grounding",
            Phase::TeacherForcing => "teacher_forcing",
            Phase::Sampling => "sampling",
        }
    }

    /// The phases `s` runs through, in order.
    fn of(s: &StageSettings) -> Vec<Phase> {
        let mut phases = Vec::new();
        if s.grounding_iterations > 0 {
            phases.push(Phase::Grounding);
        }
        if s.teacher_forcing_only > s.grounding_iterations {
            phases.push(Phase::TeacherForcing);
        }
        if s.teacher_forcing_only < s.iterations && s.grounding_iterations < s.iterations {
            phases.push(Phase::Sampling);
        }
        phases
    }

    /// `s` cut to `iterations` of this phase alone, validating one episode at the end only.
    fn settings(self, s: &StageSettings, iterations: usize) -> StageSettings {
        let mut s = StageSettings {
            iterations,
            eval_every: usize::MAX,
            eval_episodes: 1,
            resume_every: 0,
            ..s.clone()
        };
        match self {
            Phase::Grounding => s.grounding_iterations = iterations,
            Phase::TeacherForcing => {
                s.grounding_iterations = 0;
                s.teacher_forcing_only = iterations;
            }
            Phase::Sampling => {
                s.grounding_iterations = 0;
                s.teacher_forcing_only = 0;
            }
        }
        s
    }
}

#[derive(Debug, Serialize)]
pub struct TrainResult {
    pub stage: String,
    pub kind: String,
    pub phase: Phase,
    /// The models that learn in this stage.
    pub learning: Vec<String>,
    pub batch: usize,
    pub iterations: usize,
    pub iterations_per_s: f64,
    pub episodes_per_s: f64,
    /// The process's peak resident memory during this run, MiB (Linux).
    pub peak_rss_mib: Option<f64>,
}

/// Records when each iteration's report arrives.
#[derive(Default)]
struct Clock {
    stamps: Vec<Instant>,
}

impl Reporter for Clock {
    fn metrics(&mut self, _: &[MetricPoint]) -> anyhow::Result<()> {
        Ok(())
    }

    fn progress(&mut self, _done: usize, _total: usize) {
        self.stamps.push(Instant::now());
    }

    fn checkpoint(&mut self, _: &str, _: CheckpointKind, _: usize, _: &Path) -> anyhow::Result<()> {
        Ok(())
    }
}

impl Clock {
    /// Iterations per second from the first report to the one before the last (the last
    /// iteration validates).
    fn rate(&self) -> Option<f64> {
        let timed = self.stamps.get(..self.stamps.len().checked_sub(1)?)?;
        let (first, last) = (timed.first()?, timed.last()?);
        let n = timed.len().checked_sub(1).filter(|&n| n > 0)?;
        Some(n as f64 / last.duration_since(*first).as_secs_f64())
    }
}

pub fn train(args: TrainArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.iterations >= 1, "--iterations must be at least 1");
    let spec = read_spec(&args.spec)?;
    let dataset = open_dataset(&spec.dataset, &cache_dir()?, Path::new("."))?;
    let feat_dim = dataset
        .features()
        .map(|f| f.dim())
        .context("the dataset has no features: training needs them")?;
    let tmp = tempfile::tempdir()?;
    let vocab = dataset.tokenizer_record();
    let mut checkpoints = std::collections::BTreeMap::new();
    for name in &spec.chain {
        let cfg = spec.model_config(name, Some(dataset.vocab_size()), Some(feat_dim))?;
        let (_, varmap) = Agent::build(&cfg, 0, &Device::Cpu)?;
        let path = tmp.path().join(format!("{name}.safetensors"));
        save_model(&path, &varmap, &cfg, vocab.as_deref())?;
        checkpoints.insert(name.clone(), (path, cfg));
    }
    let model_of = |name: &str| {
        checkpoints
            .get(name)
            .with_context(|| format!("model {name} is not in the chain"))
    };
    let mut results = Vec::new();
    for stage in spec.stages() {
        let stage_settings = spec.settings(stage.kind);
        for phase in Phase::of(stage_settings) {
            // One untimed iteration first, one validating at the end.
            let settings = phase.settings(stage_settings, args.iterations + 2);
            let dir = tmp.path().join(format!(
                "{}-{}",
                stage.id.replace([':', '<', '>'], "-"),
                phase.as_str()
            ));
            let mut clock = Clock::default();
            reset_peak_rss();
            let inputs = StageInputs::for_kind(
                stage.kind,
                &stage.teacher,
                stage.student.as_deref(),
                Some(&spec.kd),
                |model| Ok(model_of(model)?.1.clone()),
                // N.B. timed from the seed: the weights a model starts from do not change
                // what an iteration costs.
                |_| Ok(None),
                |model| Ok(model_of(model)?.0.clone()),
            )?;
            run_stage(&inputs, &settings, &dataset, &dir, false, &mut clock)?;
            let learning = inputs.learning().into_iter().map(String::from).collect();
            let rate = clock.rate().context("too few iterations to time")?;
            let batch = match phase {
                Phase::Grounding => settings.grounding_batch_size,
                _ => settings.batch_size,
            };
            results.push(TrainResult {
                stage: stage.id.clone(),
                kind: stage.kind.as_str().to_string(),
                phase,
                learning,
                batch,
                iterations: args.iterations,
                iterations_per_s: rate,
                episodes_per_s: rate * batch as f64,
                peak_rss_mib: peak_rss_mib(),
            });
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results)?);
        return Ok(());
    }
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    println!(
        "training speed over {} iterations per stage (threads: {threads})",
        args.iterations
    );
    println!(
        "{:<10} {:<5} {:<16} {:<9} {:>6} {:>8} {:>11} {:>9}",
        "stage", "kind", "phase", "learning", "batch", "it/s", "episodes/s", "peak MiB"
    );
    for r in &results {
        println!(
            "{:<10} {:<5} {:<16} {:<9} {:>6} {:>8.2} {:>11.1} {:>9}",
            r.stage,
            r.kind,
            r.phase.as_str(),
            r.learning.join("+"),
            r.batch,
            r.iterations_per_s,
            r.episodes_per_s,
            r.peak_rss_mib.map_or("-".into(), |m| format!("{m:.0}"))
        );
    }
    Ok(())
}
