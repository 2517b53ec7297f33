//! `icod bench train SPEC`: training speed of every stage of a chain on this CPU.
//!
//! Each stage of the chain's plan runs its real runner (S1, or the S2/S3/S4 runner) for a few
//! iterations on the spec's dataset, from freshly initialised models of the spec's configs;
//! validation is cut to one episode and the clock runs between the first and the last
//! iteration's report, so set-up and validation are not counted.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle::Device;
use clap::Args;
use icod_api::spec::{StageKind, StageSettings};
use icod_distill::model::Agent;
use icod_distill::train::checkpoint::save_model;
use icod_distill::train::data::open_dataset;
use icod_distill::train::distill::{run_distill, DistillInputs, Mode, StudentInit};
use icod_distill::train::s1::run_s1;
use icod_distill::train::{CheckpointKind, MetricPoint, Reporter};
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

#[derive(Debug, Serialize)]
pub struct TrainResult {
    pub stage: String,
    pub kind: String,
    /// The models that learn in this stage.
    pub learning: Vec<String>,
    pub batch: usize,
    pub iterations: usize,
    pub iterations_per_s: f64,
    pub episodes_per_s: f64,
}

/// Records when each iteration's report arrives.
#[derive(Default)]
struct Clock {
    stamps: Vec<Instant>,
}

impl Reporter for Clock {
    fn metrics(&mut self, points: &[MetricPoint]) -> anyhow::Result<()> {
        if points.iter().any(|p| p.key == "loss") {
            self.stamps.push(Instant::now());
        }
        Ok(())
    }

    fn checkpoint(&mut self, _: &str, _: CheckpointKind, _: usize, _: &Path) -> anyhow::Result<()> {
        Ok(())
    }
}

impl Clock {
    /// Iterations per second between the first and the last report.
    fn rate(&self) -> Option<f64> {
        let (first, last) = (self.stamps.first()?, self.stamps.last()?);
        let n = self.stamps.len().checked_sub(1).filter(|&n| n > 0)?;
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
    let vocab = (!dataset.uses_encodings()).then(|| dataset.vocab().to_json());
    let mut checkpoints = std::collections::BTreeMap::new();
    for name in &spec.chain {
        let cfg = spec.model_config(name, Some(dataset.vocab_size()), Some(feat_dim))?;
        let (_, varmap) = Agent::build(&cfg, 0, &Device::Cpu)?;
        let path = tmp.path().join(format!("{name}.safetensors"));
        save_model(&path, &varmap, &cfg, vocab.as_deref())?;
        checkpoints.insert(name.clone(), (path, cfg));
    }
    let mut results = Vec::new();
    for stage in spec.stages() {
        let settings = StageSettings {
            iterations: args.iterations + 1,
            eval_every: usize::MAX,
            eval_episodes: 1,
            resume_every: 0,
            ..spec.settings(stage.kind).clone()
        };
        let dir = tmp.path().join(stage.id.replace([':', '<', '>'], "-"));
        let mut clock = Clock::default();
        let learning = match stage.kind {
            StageKind::S1 => {
                let cfg = &checkpoints[&stage.teacher].1;
                run_s1(
                    &stage.teacher,
                    cfg,
                    &settings,
                    &dataset,
                    &dir,
                    None,
                    &mut clock,
                )?;
                vec![stage.teacher.clone()]
            }
            kind => {
                let student = stage.student.clone().context("a student")?;
                let (mode, init, learning) = if kind == StageKind::S3 {
                    (
                        Mode::CoTrain,
                        StudentInit::Checkpoint(checkpoints[&student].0.clone()),
                        vec![stage.teacher.clone(), student.clone()],
                    )
                } else {
                    (
                        Mode::Distill,
                        StudentInit::Scratch(checkpoints[&student].1.clone()),
                        vec![student.clone()],
                    )
                };
                let inputs = DistillInputs {
                    mode,
                    teacher_name: stage.teacher.clone(),
                    teacher: checkpoints[&stage.teacher].0.clone(),
                    student_name: student,
                    student: init,
                };
                run_distill(
                    &inputs, &settings, &spec.kd, &dataset, &dir, false, &mut clock,
                )?;
                learning
            }
        };
        let rate = clock.rate().context("too few iterations to time")?;
        results.push(TrainResult {
            stage: stage.id.clone(),
            kind: stage.kind.as_str().to_string(),
            learning,
            batch: settings.batch_size,
            iterations: args.iterations,
            iterations_per_s: rate,
            episodes_per_s: rate * settings.batch_size as f64,
        });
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
        "{:<10} {:<5} {:<9} {:>6} {:>8} {:>11}",
        "stage", "kind", "learning", "batch", "it/s", "episodes/s"
    );
    for r in &results {
        println!(
            "{:<10} {:<5} {:<9} {:>6} {:>8.2} {:>11.1}",
            r.stage,
            r.kind,
            r.learning.join("+"),
            r.batch,
            r.iterations_per_s,
            r.episodes_per_s
        );
    }
    Ok(())
}
