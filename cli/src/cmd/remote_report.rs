//! `icod report ID [--format md|json]`: `icod run`'s report tables for a chain on a server.
//!
//! Per model, its final checkpoint (the one `icod fetch` gives) is downloaded to read its
//! architecture and measure its FPS here; its validation metrics are the points its stage
//! reported (`{model}/{split}/{metric}`, or `{split}/{metric}` for S1) at the iteration of the
//! checkpoint: for a `best` checkpoint the validation with the highest SR + SPL on val_unseen
//! (the first such, the runners' own rule), for a `last` one the last validation. Per S3, the
//! two models before (iteration 0) and after (their best validation).
//!
//! N.B. the server keeps no episode counts, so each summary's `episodes` is 0 here.

use std::path::Path;

use anyhow::Context;
use clap::{Args, ValueEnum};
use icod_api::spec::ChainSpec;
use icod_distill::eval::Summary;
use icod_worker::wire::{ChainDetail, MetricsReply, Stage};
use icod_worker::Client;

use super::client::{block_on, output_of, ServerOpts};
use super::report::{markdown, model_row, BeforeAfter, Report, S3Row, StageRow};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Format {
    Md,
    Json,
}

#[derive(Debug, Args)]
pub struct ReportArgs {
    /// The chain's id.
    id: String,
    #[arg(long, value_enum, default_value = "md")]
    format: Format,
    #[command(flatten)]
    server: ServerOpts,
}

pub fn run(args: ReportArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    let dir = tempfile::tempdir().context("creating a directory for the checkpoints")?;
    block_on(async {
        let chain = client.chain(&args.id).await?;
        let report = build(&client, &chain, dir.path()).await?;
        print(&report, args.format)
    })
}

pub fn print(report: &Report, format: Format) -> anyhow::Result<()> {
    match format {
        Format::Md => print!("{}", markdown(report)),
        Format::Json => println!("{}", serde_json::to_string_pretty(report)?),
    }
    Ok(())
}

const METRICS: [&str; 7] = ["sr", "spl", "ne", "osr", "tl", "ndtw", "sdtw"];
const SPLITS: [&str; 2] = ["val_seen", "val_unseen"];

/// One model's validation series of one stage.
struct Validations {
    prefix: String,
    reply: MetricsReply,
}

impl Validations {
    async fn read(client: &Client, stage: &Stage, model: &str) -> anyhow::Result<Self> {
        // S1 trains one model and names its points without a model prefix.
        let prefix = if stage.kind == "s1" {
            String::new()
        } else {
            format!("{model}/")
        };
        let mut keys = Vec::new();
        for split in SPLITS {
            for m in METRICS {
                keys.push(format!("{prefix}{split}/{m}"));
            }
        }
        let keys: Vec<&str> = keys.iter().map(String::as_str).collect();
        // Validation points are few (one per `eval_every`): ask for all of them.
        let reply = client.stage_metrics(&stage.id, &keys, 100_000).await?;
        Ok(Validations { prefix, reply })
    }

    fn value(&self, split: &str, metric: &str, iteration: i64) -> Option<f64> {
        let s = self
            .reply
            .series
            .get(&format!("{}{split}/{metric}", self.prefix))?;
        let i = s.iterations.iter().position(|&it| it == iteration)?;
        s.values.get(i).copied()
    }

    /// The iterations validated, ascending.
    fn iterations(&self, split: &str) -> Vec<i64> {
        self.reply
            .series
            .get(&format!("{}{split}/sr", self.prefix))
            .map(|s| s.iterations.clone())
            .unwrap_or_default()
    }

    /// The first validation with the highest SR + SPL on val_unseen (else val_seen).
    fn best_iteration(&self) -> Option<i64> {
        let split = if self.iterations("val_unseen").is_empty() {
            "val_seen"
        } else {
            "val_unseen"
        };
        let mut best: Option<(i64, f64)> = None;
        for it in self.iterations(split) {
            let score = self.value(split, "sr", it)? + self.value(split, "spl", it)?;
            if best.is_none_or(|(_, b)| score > b) {
                best = Some((it, score));
            }
        }
        best.map(|(it, _)| it)
    }

    fn last_iteration(&self) -> Option<i64> {
        SPLITS
            .iter()
            .filter_map(|s| self.iterations(s).last().copied())
            .max()
    }

    fn summary(&self, split: &str, iteration: Option<i64>) -> Option<Summary> {
        let it = iteration?;
        let v = |m| self.value(split, m, it);
        Some(Summary {
            episodes: 0,
            ne: v("ne")?,
            sr: v("sr")?,
            osr: v("osr")?,
            spl: v("spl")?,
            tl: v("tl")?,
            ndtw: v("ndtw")?,
            sdtw: v("sdtw")?,
        })
    }
}

/// Builds the report of `chain` from the server's records; checkpoints are downloaded into
/// `dir` (named by their sha256, so a file already there is reused).
pub async fn build(client: &Client, chain: &ChainDetail, dir: &Path) -> anyhow::Result<Report> {
    let spec: ChainSpec = serde_json::from_value(chain.spec.clone())
        .context("the server's copy of the chain's spec is not a spec this icod reads")?;
    let stages = chain
        .stages
        .iter()
        .map(|s| StageRow {
            id: s.name.clone(),
            finished: s.status == "succeeded",
            seconds: match (s.started_at, s.finished_at) {
                (Some(a), Some(b)) if s.status == "succeeded" => Some((b - a) as f64 / 1000.0),
                _ => None,
            },
        })
        .collect();
    let mut models = Vec::new();
    for name in &spec.chain {
        let Some(c) = output_of(client, chain, name).await? else {
            continue;
        };
        let stage = chain
            .stages
            .iter()
            .find(|s| s.id == c.stage_id)
            .with_context(|| format!("checkpoint {} names an unknown stage", c.id))?;
        let path = dir.join(format!("{}.safetensors", c.sha256));
        if !path.is_file() {
            client.download_checkpoint(&c.id, &c.sha256, &path).await?;
        }
        let vals = Validations::read(client, stage, name).await?;
        let at = if c.kind == "best" {
            vals.best_iteration()
        } else {
            vals.last_iteration()
        };
        models.push(model_row(
            name,
            &stage.name,
            format!("{} ({}, sha256 {})", c.id, c.kind, &c.sha256[..12]),
            &path,
            vals.summary("val_seen", at),
            vals.summary("val_unseen", at),
        )?);
    }
    let mut s3 = Vec::new();
    for stage in chain
        .stages
        .iter()
        .filter(|s| s.kind == "s3" && s.status == "succeeded")
    {
        let mut rows = Vec::new();
        for model in std::iter::once(&stage.teacher).chain(stage.student.as_ref()) {
            let vals = Validations::read(client, stage, model).await?;
            let best = vals.best_iteration();
            rows.push(BeforeAfter {
                model: model.clone(),
                before_seen: vals.summary("val_seen", Some(0)),
                before_unseen: vals.summary("val_unseen", Some(0)),
                after_seen: vals.summary("val_seen", best),
                after_unseen: vals.summary("val_unseen", best),
            });
        }
        s3.push(S3Row {
            stage: stage.name.clone(),
            models: rows,
        });
    }
    Ok(Report {
        chain: spec.name.clone(),
        stages,
        models,
        s3,
    })
}
