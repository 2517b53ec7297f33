//! `icod report ID [--format md|json]`: `icod run`'s report tables for a chain on a server.
//!
//! The server computes the tables from its records (`GET /api/v1/chains/{id}`, see
//! server/src/store/report.rs): per model, the checkpoint the chain hands on for it (what
//! `icod fetch` gives), its architecture, what its worker measured (parameters, GFLOPs, FPS on
//! that worker), and the validation that checkpoint was picked by; per S3, each model before
//! and after. So the CLI, the dashboard and the API show the same numbers; this only lays
//! them out.
//!
//! N.B. the server keeps no episode counts, so each summary's `episodes` is 0 here.

use anyhow::Context;
use clap::{Args, ValueEnum};
use icod_api::spec::ChainSpec;
use icod_api::status::StageStatus;
use icod_api::views::{ChainWithReport, ModelRow as ReportModel, Scores};
use icod_distill::eval::Summary;

use super::common::{block_on, ServerOpts};
use super::report::{markdown, BeforeAfter, ModelRow, Report, S3Row, StageRow};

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
    block_on(async {
        let chain = client.chain_report(&args.id).await?;
        print(&build(&chain)?, args.format)
    })
}

pub fn print(report: &Report, format: Format) -> anyhow::Result<()> {
    match format {
        Format::Md => print!("{}", markdown(report)),
        Format::Json => println!("{}", serde_json::to_string_pretty(report)?),
    }
    Ok(())
}

fn summary(s: Option<Scores>) -> Option<Summary> {
    s.map(|s| Summary {
        episodes: 0,
        ne: s.ne,
        sr: s.sr,
        osr: s.osr,
        spl: s.spl,
        tl: s.tl,
        ndtw: s.ndtw,
        sdtw: s.sdtw,
    })
}

fn model_row(m: &ReportModel) -> ModelRow {
    let c = &m.checkpoint;
    ModelRow {
        model: m.model.clone(),
        stage: m.stage.clone(),
        checkpoint: format!("{} ({}, sha256 {})", c.id, c.kind, &c.sha256[..12]),
        text_layers: m.text_layers.unwrap_or_default() as usize,
        pano_layers: m.pano_layers.unwrap_or_default() as usize,
        cross_layers: m.cross_layers.unwrap_or_default() as usize,
        hidden: m.hidden.unwrap_or_default() as usize,
        heads: m.heads.unwrap_or_default() as usize,
        params_m: m.params_m,
        gflops: m.gflops,
        fps: m.fps,
        val_seen: summary(m.val_seen),
        val_unseen: summary(m.val_unseen),
    }
}

/// The report of a chain from the server's tables.
pub fn build(chain: &ChainWithReport) -> anyhow::Result<Report> {
    let detail = &chain.detail;
    let spec: ChainSpec = serde_json::from_value(detail.spec.clone())
        .context("the server's copy of the chain's spec is not a spec this icod reads")?;
    let stages = detail
        .stages
        .iter()
        .map(|s| StageRow {
            id: s.name.clone(),
            finished: s.status == StageStatus::Succeeded,
            seconds: match (s.started_at, s.finished_at) {
                (Some(a), Some(b)) if s.status == StageStatus::Succeeded => {
                    Some((b - a) as f64 / 1000.0)
                }
                _ => None,
            },
        })
        .collect();
    let s3 = chain
        .report
        .s3
        .iter()
        .map(|r| S3Row {
            stage: r.stage.clone(),
            models: r
                .models
                .iter()
                .map(|m| BeforeAfter {
                    model: m.model.clone(),
                    before_seen: summary(m.before_seen),
                    before_unseen: summary(m.before_unseen),
                    after_seen: summary(m.after_seen),
                    after_unseen: summary(m.after_unseen),
                })
                .collect(),
        })
        .collect();
    Ok(Report {
        chain: spec.name.clone(),
        stages,
        models: chain.report.models.iter().map(model_row).collect(),
        s3,
    })
}
