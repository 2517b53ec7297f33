//! `icod bench submit`: what one chain submission costs through the API as the chains stored
//! grow (issue 19: it grew linearly with them, 8 ms at 250 chains and 42 ms at 1,500, so
//! seeding 10,000 took minutes).

use std::time::Instant;

use anyhow::Context;
use clap::Args;
use icod_api::spec::ChainSpec;
use serde::Serialize;

use super::bench_orchestrator::{percentile, InProcessServer};

#[derive(Debug, Args)]
pub struct SubmitArgs {
    /// Chains stored before each measurement, ascending (seeded straight into the store, then
    /// on PostgreSQL its statistics refreshed as autovacuum would).
    #[arg(long, value_delimiter = ',', default_values_t = [0, 10_000])]
    stored: Vec<usize>,
    /// Submissions timed at each level.
    #[arg(long, default_value_t = 200)]
    samples: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    database: super::bench_orchestrator::BenchDatabase,
}

#[derive(Debug, Serialize)]
struct Level {
    stored: usize,
    samples: usize,
    p50_ms: f64,
    p99_ms: f64,
    mean_ms: f64,
    /// Seconds the store took to take the chains up to this level.
    seed_seconds: f64,
}

/// The demo's four tiny models on synthetic houses of `seed`: every chain has its own dataset,
/// so no stage of it is a cache hit (the measurement).
fn spec(seed: usize) -> anyhow::Result<ChainSpec> {
    let text = format!(
        "name = \"submit-{seed}\"\nchain = [\"L\", \"B\", \"M\", \"S\"]\n\
         [dataset.synthetic]\nseed = {seed}\n\
         [models.L]\npreset = \"tiny-l\"\n[models.B]\npreset = \"tiny-b\"\n\
         [models.M]\npreset = \"tiny-m\"\n[models.S]\npreset = \"tiny-s\"\n"
    );
    Ok(ChainSpec::from_toml(&text)?)
}

async fn bench(args: &SubmitArgs) -> anyhow::Result<Vec<Level>> {
    let admin = "icod-bench-submit-admin".to_string();
    let server = InProcessServer::start(&admin, &args.database).await?;
    let client = reqwest::Client::new();
    let mut stored = 0;
    let mut levels = Vec::new();
    for &level in &args.stored {
        let started = Instant::now();
        while stored < level {
            server.store.create_chain(&spec(stored)?, 3).await?;
            stored += 1;
        }
        server.store.refresh_statistics().await?;
        let seed_seconds = started.elapsed().as_secs_f64();
        let mut ms = Vec::with_capacity(args.samples);
        for _ in 0..args.samples {
            let body = spec(stored)?;
            let t = Instant::now();
            let r = client
                .post(format!("{}/api/v1/chains", server.url))
                .bearer_auth(&admin)
                .json(&body)
                .send()
                .await?;
            anyhow::ensure!(r.status().is_success(), "submit: {}", r.status());
            r.bytes().await?;
            ms.push(t.elapsed().as_secs_f64() * 1000.0);
            stored += 1;
        }
        let mean_ms = ms.iter().sum::<f64>() / ms.len() as f64;
        ms.sort_by(f64::total_cmp);
        levels.push(Level {
            stored: level,
            samples: args.samples,
            p50_ms: percentile(&ms, 0.5),
            p99_ms: percentile(&ms, 0.99),
            mean_ms,
            seed_seconds,
        });
        tracing::info!(level, "measured");
    }
    server.stop().await?;
    Ok(levels)
}

pub fn run(args: SubmitArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.samples >= 1, "--samples must be at least 1");
    anyhow::ensure!(
        args.stored.windows(2).all(|w| w[0] <= w[1]),
        "--stored must be ascending"
    );
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let levels = runtime.block_on(bench(&args))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&levels)?);
        return Ok(());
    }
    println!("| chains stored | submits | p50 (ms) | p99 (ms) | mean (ms) | seeding (s) |");
    println!("|---:|---:|---:|---:|---:|---:|");
    for l in &levels {
        println!(
            "| {} | {} | {:.2} | {:.2} | {:.2} | {:.1} |",
            l.stored, l.samples, l.p50_ms, l.p99_ms, l.mean_ms, l.seed_seconds
        );
    }
    Ok(())
}
