//! `DIR/report.json` and `DIR/report.md`: what a researcher would put in a paper after a chain.
//!
//! (a) per model — its final checkpoint, the output of the last stage that touched it — the
//! paper's Tables 2–3: layers, hidden size, parameters, GFLOPs of one decision step at the
//! paper's measuring setting, decision steps per second on this CPU (batch 1), and validation
//! metrics; (b) per S3 the paper's Table 5: both models before and after co-training. Every
//! number comes from the stage records and the checkpoints on disk.

use std::fmt::Write as _;
use std::path::Path;

use icod_api::spec::{ChainSpec, StageKind, StagePlan};
use icod_distill::eval::Summary;
use icod_distill::model::{flops_per_step, time_steps, PAPER_SETTING};
use icod_distill::train::checkpoint::load_model;
use icod_distill::train::ModelOutcome;
use serde::{Deserialize, Serialize};

/// What a finished stage leaves in `stage.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageRecord {
    pub id: String,
    pub status: String,
    pub seconds: f64,
    pub best_step: Option<usize>,
    /// `[split, metrics]` of the final validation of the model the stage trained last.
    pub final_eval: Vec<(String, Summary)>,
    /// Each model of the stage: before, after, and the checkpoint it hands on (paths relative
    /// to the run directory).
    #[serde(default)]
    pub models: Vec<ModelOutcome>,
}

impl StageRecord {
    /// The checkpoint this stage hands on for `model`, if it touched it.
    pub fn output_of(&self, model: &str) -> Option<&ModelOutcome> {
        self.models.iter().find(|m| m.name == model)
    }
}

/// How long each model's FPS is measured, in seconds.
const FPS_SECONDS: f64 = 1.0;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report {
    pub chain: String,
    pub stages: Vec<StageRow>,
    pub models: Vec<ModelRow>,
    pub s3: Vec<S3Row>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageRow {
    pub id: String,
    pub finished: bool,
    pub seconds: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelRow {
    pub model: String,
    /// The stage whose output this row describes.
    pub stage: String,
    pub checkpoint: String,
    pub text_layers: usize,
    pub pano_layers: usize,
    pub cross_layers: usize,
    pub hidden: usize,
    pub heads: usize,
    /// Absent when not measured (a chain on a server from before workers reported them).
    pub params_m: Option<f64>,
    pub gflops: Option<f64>,
    /// Decision steps per second at batch 1 on the machine that ran the stage.
    pub fps: Option<f64>,
    pub val_seen: Option<Summary>,
    pub val_unseen: Option<Summary>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct S3Row {
    pub stage: String,
    pub models: Vec<BeforeAfter>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BeforeAfter {
    pub model: String,
    pub before_seen: Option<Summary>,
    pub before_unseen: Option<Summary>,
    pub after_seen: Option<Summary>,
    pub after_unseen: Option<Summary>,
}

fn split_of(evals: &[(String, Summary)], split: &str) -> Option<Summary> {
    evals.iter().find(|(s, _)| s == split).map(|(_, s)| *s)
}

/// Builds the report from the finished stages.
pub fn build(
    spec: &ChainSpec,
    stages: &[StagePlan],
    records: &[StageRecord],
    out: &Path,
) -> anyhow::Result<Report> {
    let stage_rows = stages
        .iter()
        .map(|s| {
            let r = records.iter().find(|r| r.id == s.id);
            StageRow {
                id: s.id.clone(),
                finished: r.is_some(),
                seconds: r.map(|r| r.seconds),
            }
        })
        .collect();
    let mut models = Vec::new();
    for name in &spec.chain {
        let Some((record, outcome)) = records
            .iter()
            .rev()
            .find_map(|r| r.output_of(name).map(|m| (r, m)))
        else {
            continue;
        };
        models.push(model_row(
            name,
            &record.id,
            outcome.output.display().to_string(),
            &out.join(&outcome.output),
            split_of(&outcome.after, "val_seen"),
            split_of(&outcome.after, "val_unseen"),
        )?);
    }
    let s3 = stages
        .iter()
        .filter(|s| s.kind == StageKind::S3)
        .filter_map(|s| records.iter().find(|r| r.id == s.id))
        .map(|r| S3Row {
            stage: r.id.clone(),
            models: r
                .models
                .iter()
                .map(|m| BeforeAfter {
                    model: m.name.clone(),
                    before_seen: split_of(&m.before, "val_seen"),
                    before_unseen: split_of(&m.before, "val_unseen"),
                    after_seen: split_of(&m.after, "val_seen"),
                    after_unseen: split_of(&m.after, "val_unseen"),
                })
                .collect(),
        })
        .collect();
    Ok(Report {
        chain: spec.name.clone(),
        stages: stage_rows,
        models,
        s3,
    })
}

/// A model's row: its architecture and cost read from the checkpoint at `path` (its FPS
/// measured here), with the validation metrics given.
pub fn model_row(
    model: &str,
    stage: &str,
    checkpoint: String,
    path: &Path,
    val_seen: Option<Summary>,
    val_unseen: Option<Summary>,
) -> anyhow::Result<ModelRow> {
    let loaded = load_model(path)?;
    let cfg = &loaded.config;
    let (steps, elapsed) = time_steps(&loaded.agent, 1, 1, FPS_SECONDS)?;
    Ok(ModelRow {
        model: model.to_string(),
        stage: stage.to_string(),
        checkpoint,
        text_layers: cfg.text_layers,
        pano_layers: cfg.pano_layers,
        cross_layers: cfg.cross_layers,
        hidden: cfg.hidden,
        heads: cfg.heads,
        params_m: Some(cfg.param_count() as f64 / 1e6),
        gflops: Some(flops_per_step(cfg, PAPER_SETTING).total() as f64 / 1e9),
        fps: Some(steps as f64 / elapsed.as_secs_f64()),
        val_seen,
        val_unseen,
    })
}

fn pct(s: &Option<Summary>, f: impl Fn(&Summary) -> f64) -> String {
    s.as_ref()
        .map_or("–".to_string(), |s| format!("{:.1}", f(s) * 100.0))
}

fn fixed(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".to_string(), |v| format!("{v:.digits$}"))
}

/// The report as Markdown tables.
pub fn markdown(r: &Report) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# Chain `{}`\n", r.chain);
    let _ = writeln!(md, "## Stages\n");
    let _ = writeln!(md, "| stage | finished | wall time |");
    let _ = writeln!(md, "|---|---|---|");
    for s in &r.stages {
        let _ = writeln!(
            md,
            "| {} | {} | {} |",
            s.id,
            if s.finished { "yes" } else { "no" },
            s.seconds.map_or("–".into(), |t| format!("{t:.0} s"))
        );
    }
    let _ = writeln!(
        md,
        "\n## Models (final checkpoints)\n\nGFLOPs: one decision step at batch {}, instruction \
         length {}, {} candidates, {} visited nodes. FPS: decision steps per second at batch 1 \
         on the machine that ran the stage. Metrics in %, NE in metres.\n",
        PAPER_SETTING.batch, PAPER_SETTING.text_len, PAPER_SETTING.cands, PAPER_SETTING.visited
    );
    let _ = writeln!(
        md,
        "| model | from | layers | hidden | params (M) | GFLOPs | FPS | seen SR | seen SPL | \
         unseen SR | unseen SPL | NE | OSR | nDTW | sDTW |"
    );
    let _ = writeln!(
        md,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for m in &r.models {
        let u = &m.val_unseen;
        let _ = writeln!(
            md,
            "| {} | {} | {}/{}/{} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            m.model,
            m.stage,
            m.text_layers,
            m.pano_layers,
            m.cross_layers,
            m.hidden,
            fixed(m.params_m, 3),
            fixed(m.gflops, 4),
            fixed(m.fps, 1),
            pct(&m.val_seen, |s| s.sr),
            pct(&m.val_seen, |s| s.spl),
            pct(u, |s| s.sr),
            pct(u, |s| s.spl),
            u.as_ref().map_or("–".into(), |s| format!("{:.2}", s.ne)),
            pct(u, |s| s.osr),
            pct(u, |s| s.ndtw),
            pct(u, |s| s.sdtw),
        );
    }
    if !r.s3.is_empty() {
        let _ = writeln!(md, "\n## Co-training (S3): before → after\n");
        let _ = writeln!(
            md,
            "| stage | model | seen SR | seen SPL | unseen SR | unseen SPL | unseen NE | \
             unseen OSR | unseen nDTW | unseen sDTW |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
        for s in &r.s3 {
            for m in &s.models {
                let arrow = |b: &Option<Summary>, a: &Option<Summary>, f: fn(&Summary) -> f64| {
                    format!("{} → {}", pct(b, f), pct(a, f))
                };
                let ne = |s: &Option<Summary>| {
                    s.as_ref().map_or("–".into(), |s| format!("{:.2}", s.ne))
                };
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} | {} → {} | {} | {} | {} |",
                    s.stage,
                    m.model,
                    arrow(&m.before_seen, &m.after_seen, |s| s.sr),
                    arrow(&m.before_seen, &m.after_seen, |s| s.spl),
                    arrow(&m.before_unseen, &m.after_unseen, |s| s.sr),
                    arrow(&m.before_unseen, &m.after_unseen, |s| s.spl),
                    ne(&m.before_unseen),
                    ne(&m.after_unseen),
                    arrow(&m.before_unseen, &m.after_unseen, |s| s.osr),
                    arrow(&m.before_unseen, &m.after_unseen, |s| s.ndtw),
                    arrow(&m.before_unseen, &m.after_unseen, |s| s.sdtw),
                );
            }
        }
    }
    md
}

pub fn write(out: &Path, report: &Report) -> anyhow::Result<()> {
    std::fs::write(
        out.join("report.json"),
        serde_json::to_string_pretty(report)?,
    )?;
    std::fs::write(out.join("report.md"), markdown(report))?;
    Ok(())
}
