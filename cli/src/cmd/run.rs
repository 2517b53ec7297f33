//! `icod run SPEC --out DIR [--until STAGE]`: a whole chain in this process, no server.
//!
//! The output directory is the run's state: the spec it was started with, the generated
//! dataset, and one directory per stage holding its checkpoints, `metrics.jsonl` and, once the
//! stage has finished, `stage.json`. Running again with the same directory skips finished
//! stages and resumes an interrupted one from its newest resume checkpoint.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{bail, Context};
use clap::Args;
use icod_api::metric::MetricKey;
use icod_api::spec::{ChainSpec, StageKind, StagePlan};
use icod_distill::train::data::open_dataset;
use icod_distill::train::init_weights::WeightsFile;
use icod_distill::train::{run_stage, CheckpointKind, MetricPoint, Reporter, StageInputs};
use indicatif::{ProgressBar, ProgressStyle};

use super::common::read_spec;
use super::report::StageRecord;

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The chain spec (TOML).
    spec: PathBuf,
    /// The run directory (created; reused to resume).
    #[arg(long)]
    out: PathBuf,
    /// Stop after this stage (e.g. `s1:L`).
    #[arg(long)]
    until: Option<String>,
    /// Threads for tensor ops. One is fastest for the tiny models (candle's thread pool costs
    /// more than it saves at their sizes); raise it for paper-sized ones.
    #[arg(long, env = "RAYON_NUM_THREADS", default_value_t = 1)]
    threads: usize,
}

/// A stage's directory name: `s1:L` → `s1-L`, `s3:L<>B` → `s3-L-B`.
pub fn stage_dir(out: &Path, id: &str) -> PathBuf {
    let name: String = id
        .replace("<>", "-")
        .chars()
        .map(|c| if c == ':' || c == '>' { '-' } else { c })
        .collect();
    out.join("stages").join(name)
}

/// Writes metrics as JSON lines and drives a progress bar.
struct LocalReporter {
    metrics: std::fs::File,
    bar: ProgressBar,
    last_loss: Option<f64>,
    last_sr: Option<f64>,
}

impl Reporter for LocalReporter {
    fn metrics(&mut self, points: &[MetricPoint]) -> anyhow::Result<()> {
        for p in points {
            serde_json::to_writer(&mut self.metrics, p)?;
            self.metrics.write_all(b"\n")?;
            if p.key == "loss" {
                self.last_loss = Some(p.value);
            } else if p
                .key
                .parse::<MetricKey>()
                .is_ok_and(|k| k.as_validation() == Some(("val_unseen", "sr")))
            {
                self.last_sr = Some(p.value);
            }
        }
        self.metrics.flush()?;
        let mut msg = String::new();
        if let Some(l) = self.last_loss {
            msg.push_str(&format!("loss {l:.3}"));
        }
        if let Some(sr) = self.last_sr {
            msg.push_str(&format!("  val_unseen SR {:.1}%", sr * 100.0));
        }
        self.bar.set_message(msg);
        Ok(())
    }

    fn checkpoint(
        &mut self,
        _: &str,
        kind: CheckpointKind,
        it: usize,
        file: &Path,
    ) -> anyhow::Result<()> {
        tracing::info!(kind = kind.as_str(), iteration = it, file = %file.display(), "checkpoint");
        Ok(())
    }

    fn progress(&mut self, done: usize, total: usize) {
        self.bar.set_length(total as u64);
        self.bar.set_position(done as u64);
    }

    fn should_stop(&mut self) -> bool {
        INTERRUPTED.load(Ordering::SeqCst)
    }
}

/// Set by the first Ctrl-C (SIGINT): the running stage stops after its current iteration and
/// writes a resume checkpoint, so no finished iteration is lost. A second Ctrl-C exits at once.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Exit code after an interruption (128 + SIGINT, as shells report it).
const EXIT_INTERRUPTED: i32 = 130;

/// Watches for Ctrl-C on a thread of its own: the training loop runs on this one.
fn watch_interrupts() -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .build()
        .context("starting the signal watcher")?;
    std::thread::spawn(move || {
        runtime.block_on(async {
            while tokio::signal::ctrl_c().await.is_ok() {
                if INTERRUPTED.swap(true, Ordering::SeqCst) {
                    std::process::exit(EXIT_INTERRUPTED);
                }
                eprintln!(
                    "interrupted: stopping after this iteration and saving a resume checkpoint \
                     (Ctrl-C again to quit at once)"
                );
            }
        })
    });
    Ok(())
}

pub fn run(args: RunArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.threads >= 1, "--threads must be at least 1");
    watch_interrupts()?;
    // N.B. candle sizes its thread pool from this variable on first use, which is after this.
    std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string());
    let spec = read_spec(&args.spec)?;
    check_inits_exist(&spec)?;
    let stages = spec.stages();
    let last = match &args.until {
        Some(id) => stages.iter().position(|s| &s.id == id).with_context(|| {
            format!(
                "--until {id}: no such stage; this chain's stages are {}",
                stages
                    .iter()
                    .map(|s| s.id.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })?,
        None => stages.len() - 1,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    pin_spec(&args.out, &spec)?;
    let dataset = open_dataset(&spec.dataset, &args.out.join("data"), Path::new("."))?;
    let feat_dim = dataset
        .features()
        .map(|f| f.dim())
        .context("the dataset has no features: training needs them")?;
    eprintln!(
        "dataset {} ({} train episodes, fingerprint {})",
        dataset.root().display(),
        dataset.split("train")?.len(),
        &dataset.fingerprint()[..12]
    );
    let mut records: Vec<StageRecord> = Vec::new();
    for stage in &stages[..=last] {
        let dir = stage_dir(&args.out, &stage.id);
        let record_file = dir.join("stage.json");
        if record_file.is_file() {
            let record: StageRecord = serde_json::from_str(&std::fs::read_to_string(&record_file)?)
                .with_context(|| format!("{}: not a stage record", record_file.display()))?;
            eprintln!("{}: finished earlier, skipped", stage.id);
            records.push(record);
            continue;
        }
        std::fs::create_dir_all(&dir)?;
        let started = Instant::now();
        let result = run_one_stage(&spec, stage, &dataset, feat_dim, &args.out, &records, &dir);
        if INTERRUPTED.load(Ordering::SeqCst) {
            eprintln!(
                "{}: stopped; its resume checkpoint is in {}. Run the same command again to \
                 continue.",
                stage.id,
                dir.display()
            );
            std::process::exit(EXIT_INTERRUPTED);
        }
        let mut record = result?;
        record.seconds = started.elapsed().as_secs_f64();
        for m in &mut record.models {
            relativise(&mut m.output, &args.out);
            if let Some(last) = &mut m.last {
                relativise(last, &args.out);
            }
        }
        std::fs::write(&record_file, serde_json::to_string_pretty(&record)?)?;
        print_stage(&record);
        records.push(record);
    }
    let report = super::report::build(&spec, &stages, &records, &args.out)?;
    super::report::write(&args.out, &report)?;
    eprintln!(
        "report: {} and {}",
        args.out.join("report.md").display(),
        args.out.join("report.json").display()
    );
    Ok(())
}

/// Stores `path` relative to the run directory, so the directory can be moved.
fn relativise(path: &mut PathBuf, out: &Path) {
    if let Ok(rel) = path.strip_prefix(out) {
        *path = rel.to_path_buf();
    }
}

/// The weights file `model` starts from in a local run: its `init`, a path relative to the
/// current directory.
fn local_init(spec: &ChainSpec, model: &str) -> Option<WeightsFile> {
    let m = spec.models.get(model)?;
    Some(WeightsFile::for_spec(PathBuf::from(m.init.as_ref()?), m))
}

/// Every `init` is a file: checked before the first stage, not when a student's turn comes
/// after hours of training.
fn check_inits_exist(spec: &ChainSpec) -> anyhow::Result<()> {
    for (name, model) in &spec.models {
        if let Some(init) = &model.init {
            anyhow::ensure!(
                Path::new(init).is_file(),
                "models.{name}.init: {init}: no such file (a local run reads init from a file; \
                 a checkpoint id is for `icod submit`)"
            );
        }
    }
    Ok(())
}

/// The newest checkpoint of `model` among the finished stages.
fn checkpoint_of(model: &str, records: &[StageRecord], out: &Path) -> anyhow::Result<PathBuf> {
    records
        .iter()
        .rev()
        .find_map(|r| r.output_of(model))
        .map(|m| out.join(&m.output))
        .with_context(|| format!("no finished stage has produced model {model}"))
}

fn progress_bar(id: &str, iterations: usize) -> ProgressBar {
    let bar = ProgressBar::new(iterations as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>10} [{bar:30}] {pos}/{len} it  {elapsed_precise} eta {eta}  {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(id.to_string());
    bar
}

fn local_reporter(dir: &Path, bar: &ProgressBar) -> anyhow::Result<LocalReporter> {
    let metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("metrics.jsonl"))?;
    Ok(LocalReporter {
        metrics,
        bar: bar.clone(),
        last_loss: None,
        last_sr: None,
    })
}

/// Runs `stage` in `dir` with the stage runner, from the models the finished stages produced.
fn run_one_stage(
    spec: &ChainSpec,
    stage: &StagePlan,
    dataset: &icod_distill::env::Dataset,
    feat_dim: usize,
    out: &Path,
    records: &[StageRecord],
    dir: &Path,
) -> anyhow::Result<StageRecord> {
    let inputs = StageInputs::for_kind(
        stage.kind,
        &stage.teacher,
        stage.student.as_deref(),
        Some(&spec.kd),
        |model| Ok(spec.model_config(model, Some(dataset.vocab_size()), Some(feat_dim))?),
        |model| Ok(local_init(spec, model)),
        |model| checkpoint_of(model, records, out),
    )?;
    let settings = spec.settings(stage.kind);
    let bar = progress_bar(&stage.id, settings.iterations);
    let resume = inputs.can_resume(dir);
    if resume {
        bar.suspend(|| {
            eprintln!(
                "{}: resuming from the checkpoints in {}",
                stage.id,
                dir.display()
            )
        });
    } else if stage.kind != StageKind::S1 {
        bar.suspend(|| eprintln!("{}: validating the models before training", stage.id));
    }
    let mut reporter = local_reporter(dir, &bar)?;
    let outcome = run_stage(&inputs, settings, dataset, dir, resume, &mut reporter)?;
    bar.finish();
    let final_eval = outcome
        .models
        .iter()
        .rfind(|m| m.trained)
        .map(|m| m.final_eval.clone())
        .unwrap_or_default();
    Ok(StageRecord {
        id: stage.id.clone(),
        status: "done".into(),
        seconds: 0.0,
        best_step: outcome.best_step(),
        final_eval,
        models: outcome.models,
    })
}

/// Keeps a copy of the spec in the run directory and refuses to continue a run of another spec.
fn pin_spec(out: &Path, spec: &ChainSpec) -> anyhow::Result<()> {
    let file = out.join("spec.json");
    let json = serde_json::to_string_pretty(spec)?;
    if file.is_file() {
        let old = std::fs::read_to_string(&file)?;
        let old: ChainSpec = serde_json::from_str(&old)
            .with_context(|| format!("{}: not a chain spec", file.display()))?;
        if &old != spec {
            bail!(
                "{} holds a run of a different spec; use another --out to start a new run",
                out.display()
            );
        }
        return Ok(());
    }
    std::fs::write(&file, json)?;
    Ok(())
}

fn print_stage(r: &StageRecord) {
    println!(
        "{} done in {:.0} s (best at iteration {})",
        r.id,
        r.seconds,
        r.best_step.map_or("-".into(), |s| s.to_string())
    );
    println!(
        "  {:<13} {:>6} {:>6} {:>7} {:>6} {:>6} {:>6}",
        "split", "SR", "SPL", "NE", "OSR", "nDTW", "sDTW"
    );
    let rows: Vec<(String, &icod_distill::eval::Summary)> = if r.models.len() > 1 {
        r.models
            .iter()
            .flat_map(|m| {
                m.after
                    .iter()
                    .map(|(split, s)| (format!("{} {split}", m.name), s))
            })
            .collect()
    } else {
        r.final_eval
            .iter()
            .map(|(split, s)| (split.clone(), s))
            .collect()
    };
    for (split, s) in rows {
        println!(
            "  {:<13} {:>5.1}% {:>5.1}% {:>6.2}m {:>5.1}% {:>5.1}% {:>5.1}%",
            split,
            s.sr * 100.0,
            s.spl * 100.0,
            s.ne,
            s.osr * 100.0,
            s.ndtw * 100.0,
            s.sdtw * 100.0
        );
    }
}
