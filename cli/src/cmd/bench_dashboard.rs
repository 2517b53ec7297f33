//! `icod bench dashboard`: how fast the server renders the dashboard with a big database.
//!
//! A real server (icod-server's library, in this process, on loopback, with a temporary data
//! dir) is filled through its store: `--chains` chains of four models (seven stages each);
//! `--points` metric points spread over the S1 stages of the first `--metric-chains` chains,
//! which are leased, reported on and completed like a worker would; every second remaining
//! chain canceled. Then each page is fetched `--requests` times over a kept-alive loopback
//! connection: the time is the server's (rendering and queries) plus one loopback round trip.

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use icod_api::spec::ChainSpec;
use icod_server::store::metrics::Point;
use icod_server::store::tokens::Role;
use icod_server::store::workers::WorkerInfo;
use icod_server::store::Store;
use serde::Serialize;

use super::bench_orchestrator::{percentile, InProcessServer};

#[derive(Debug, Args)]
pub struct DashboardArgs {
    /// Chains in the database.
    #[arg(long, default_value_t = 2000)]
    chains: usize,
    /// Metric points in the database.
    #[arg(long, default_value_t = 200_000)]
    points: usize,
    /// Chains whose S1 carries the points.
    #[arg(long, default_value_t = 40)]
    metric_chains: usize,
    /// Requests per page timed.
    #[arg(long, default_value_t = 50)]
    requests: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    database: super::bench_orchestrator::BenchDatabase,
}

#[derive(Debug, Serialize)]
struct PageTime {
    page: String,
    path: String,
    bytes: usize,
    p50_ms: f64,
    p99_ms: f64,
}

#[derive(Debug, Serialize)]
struct Results {
    chains: usize,
    points: usize,
    seed_seconds: f64,
    pages: Vec<PageTime>,
}

fn spec(i: usize) -> anyhow::Result<ChainSpec> {
    // N.B. `cache = false`: identical chains would otherwise share their stages' results.
    let text = format!(
        "name = \"bench-{i}\"\nchain = [\"L\", \"B\", \"M\", \"S\"]\ncache = false\n\
         [dataset.synthetic]\nseed = 1\n\
         [models.L]\npreset = \"tiny-l\"\n[models.B]\npreset = \"tiny-b\"\n\
         [models.M]\npreset = \"tiny-m\"\n[models.S]\npreset = \"tiny-s\"\n\
         [s1]\niterations = 2000\n"
    );
    Ok(ChainSpec::from_toml(&text)?)
}

/// What an S1 reports: four training series every iteration, both splits' seven validation
/// metrics every 50.
fn s1_points(iterations: i64) -> Vec<Point> {
    let mut points = Vec::new();
    for it in 1..=iterations {
        let x = it as f64;
        for (key, value) in [
            ("loss", 2.0 / x.sqrt()),
            ("loss/teacher_forcing", 1.8 / x.sqrt()),
            ("grad_norm", 1.0 + 1.0 / x),
            ("lr", 1e-4),
        ] {
            points.push(Point {
                iteration: it,
                key: key.to_string(),
                value,
            });
        }
        if it % 50 == 0 {
            for split in ["val_seen", "val_unseen"] {
                for m in ["sr", "spl", "ne", "osr", "tl", "ndtw", "sdtw"] {
                    points.push(Point {
                        iteration: it,
                        key: format!("{split}/{m}"),
                        value: (x / (x + 500.0)).min(1.0),
                    });
                }
            }
        }
    }
    points
}

async fn seed(store: &Store, args: &DashboardArgs) -> anyhow::Result<(String, String)> {
    let mut ids = Vec::with_capacity(args.chains);
    for i in 0..args.chains {
        ids.push(store.create_chain(&spec(i)?, 3).await?);
    }
    let token = store.create_token("bench worker", Role::Worker).await?;
    let worker = store
        .register_worker(
            &WorkerInfo {
                name: "bench-w".into(),
                ..WorkerInfo::default()
            },
            &token.info.id,
        )
        .await?
        .worker;
    let per_stage = args.points / args.metric_chains.max(1);
    // Iterations whose points add up to `per_stage`: 4 a step, 14 more every 50.
    let iterations = (per_stage as f64 / (4.0 + 14.0 / 50.0)).round() as i64;
    let (mut chain, mut stage) = (String::new(), String::new());
    let mut stored = 0;
    for _ in 0..args.metric_chains.min(args.chains) {
        let grant = store
            .grant(&worker.id, Duration::from_secs(600))
            .await?
            .context("no stage was ready")?;
        let points = s1_points(iterations);
        for batch in points.chunks(500) {
            stored += store
                .insert_metrics(&grant.lease_id, &worker.id, batch)
                .await?;
        }
        store.complete(&grant.lease_id, &worker.id).await?;
        (chain, stage) = (grant.chain_id, grant.stage_id);
    }
    for id in ids.iter().skip(args.metric_chains).step_by(2) {
        store.cancel_chain(id).await?;
    }
    tracing::info!(points = stored, "seeded");
    Ok((chain, stage))
}

async fn bench(args: &DashboardArgs) -> anyhow::Result<Results> {
    let admin = "icod-bench-dashboard-admin".to_string();
    let server = InProcessServer::start(&admin, &args.database).await?;
    let (url, store) = (server.url.clone(), &server.store);
    let started = Instant::now();
    let (chain, stage) = seed(store, args).await?;
    store.refresh_statistics().await?;
    let seed_seconds = started.elapsed().as_secs_f64();

    let client = reqwest::Client::new();
    let pages = [
        ("chains, first page", "/".to_string()),
        (
            "chains, canceled, page 10",
            "/?status=canceled&page=10".to_string(),
        ),
        ("a chain", format!("/chains/{chain}")),
        (
            "a stage's curves (JSON)",
            format!("/api/v1/stages/{stage}/metrics?max_points=400"),
        ),
        ("workers", "/workers".to_string()),
    ];
    let mut times = Vec::new();
    for (page, path) in pages {
        let mut ms = Vec::with_capacity(args.requests);
        let mut bytes = 0;
        for _ in 0..args.requests.max(1) {
            let t = Instant::now();
            let r = client
                .get(format!("{url}{path}"))
                .bearer_auth(&admin)
                .send()
                .await?;
            anyhow::ensure!(r.status().is_success(), "{path}: {}", r.status());
            bytes = r.bytes().await?.len();
            ms.push(t.elapsed().as_secs_f64() * 1000.0);
        }
        ms.sort_by(f64::total_cmp);
        times.push(PageTime {
            page: page.to_string(),
            path,
            bytes,
            p50_ms: percentile(&ms, 0.5),
            p99_ms: percentile(&ms, 0.99),
        });
    }
    let points = store.stats().await?.metric_points;
    server.stop().await?;
    Ok(Results {
        chains: args.chains,
        points: points as usize,
        seed_seconds,
        pages: times,
    })
}

pub fn run(args: DashboardArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.chains >= 1, "--chains must be at least 1");
    anyhow::ensure!(
        args.metric_chains >= 1 && args.metric_chains <= args.chains,
        "--metric-chains must be between 1 and --chains"
    );
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let r = runtime.block_on(bench(&args))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{} chains, {} metric points (seeded in {:.1} s); {} requests per page",
            r.chains, r.points, r.seed_seconds, args.requests
        );
        println!("| page | path | bytes | p50 (ms) | p99 (ms) |");
        println!("|---|---|---:|---:|---:|");
        for p in &r.pages {
            println!(
                "| {} | `{}` | {} | {:.2} | {:.2} |",
                p.page, p.path, p.bytes, p.p50_ms, p.p99_ms
            );
        }
    }
    Ok(())
}
