//! `icod bench orchestrator`: how fast the server hands out stages and takes in metrics.
//!
//! A real server (icod-server's library, in this process, on loopback, with a temporary data
//! dir) and N simulated workers speaking the real HTTP protocol with `icod_worker::Client`:
//! they register, long-poll for leases, post metric batches and complete, but train nothing.
//!
//! Latency: M one-stage chains are submitted one after another, each once the previous one is
//! done, so exactly one stage is ready at a time and every worker is idle in a long poll. A
//! stage's latency runs from sending its submit request to a worker holding its grant: an
//! upper bound on ready → grant, since it includes the submit's own round trip, which is
//! reported beside it (send → answer) to tell the two apart. The first `--warmup` stages run
//! the same way untimed (a new server's first statements are planned afresh).
//!
//! Ingestion: N more chains are submitted at once; each worker posts its batches of 500
//! points concurrently with the others; points/s = all points / (last batch answered − first
//! batch sent).

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use icod_api::lease::Point;
use icod_api::spec::ChainSpec;
use icod_server::store::tokens::Role;
use icod_server::store::Store;
use icod_server::{Application, Config};
use icod_worker::Client;
use serde::Serialize;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

#[derive(Debug, Args)]
pub struct OrchestratorArgs {
    /// Simulated workers long-polling.
    #[arg(long, default_value_t = 4)]
    workers: usize,
    /// Stages timed for the ready → grant latency.
    #[arg(long, default_value_t = 300)]
    stages: usize,
    /// Stages run the same way first, untimed: a new server's pooled connections plan each
    /// statement afresh for its first few runs (PostgreSQL's custom plans, 0.3–0.6 ms each),
    /// which a server that has run for a while no longer pays.
    #[arg(long, default_value_t = 100)]
    warmup: usize,
    /// Metric batches (of 500 points) each worker posts in the ingestion phase.
    #[arg(long, default_value_t = 20)]
    batches: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    database: BenchDatabase,
}

/// Which database the benches' server keeps its state in.
#[derive(Debug, Clone, Args)]
pub struct BenchDatabase {
    /// The server's database: a new SQLite file in a temporary folder by default, or an empty
    /// PostgreSQL database (postgres://…; what the bench stores stays there).
    #[arg(long = "database-url", value_parser = crate::cmd::server::database_url)]
    pub url: Option<String>,
}

const BATCH: usize = 500;

#[derive(Debug, Serialize)]
struct Results {
    workers: usize,
    stages: usize,
    warmup: usize,
    grant_p50_ms: f64,
    grant_p99_ms: f64,
    grant_max_ms: f64,
    submit_p50_ms: f64,
    submit_p99_ms: f64,
    ingest_points: usize,
    ingest_seconds: f64,
    ingest_points_per_second: f64,
}

/// What a simulated worker tells the bench.
enum Report {
    Granted {
        chain_id: String,
        at: Instant,
    },
    Ingested {
        points: usize,
        start: Instant,
        end: Instant,
    },
    Completed {
        chain_id: String,
    },
}

fn spec(i: usize) -> anyhow::Result<ChainSpec> {
    // N.B. `cache = false`: these chains are identical but for their names, and a cached
    // stage would succeed without a lease.
    let text = format!(
        "name = \"bench-{i}\"\nchain = [\"L\"]\ncache = false\n\
         [dataset.synthetic]\nseed = 1\n[models.L]\npreset = \"tiny-s\"\n"
    );
    Ok(ChainSpec::from_toml(&text)?)
}

/// Leases, optionally posts metrics, completes; until `stop`.
async fn worker(
    client: Client,
    name: String,
    batches: usize,
    tx: mpsc::UnboundedSender<Report>,
    ingest: tokio::sync::watch::Receiver<bool>,
    stop: CancellationToken,
) -> anyhow::Result<()> {
    let me = client.register(&name, &Default::default()).await?;
    let client = client.as_worker(&me.key);
    loop {
        let grant = tokio::select! {
            g = client.lease(&me.worker.id, Duration::from_secs(20)) => g?,
            _ = stop.cancelled() => return Ok(()),
        };
        let Some(grant) = grant else { continue };
        let _ = tx.send(Report::Granted {
            chain_id: grant.chain_id.clone(),
            at: Instant::now(),
        });
        if *ingest.borrow() {
            let start = Instant::now();
            let mut points = 0;
            for b in 0..batches {
                let batch: Vec<Point> = (0..BATCH)
                    .map(|i| Point {
                        iteration: (b * BATCH + i) as i64,
                        key: "loss".into(),
                        value: i as f64,
                    })
                    .collect();
                client.metrics(&grant.lease_id, &batch).await?;
                points += batch.len();
            }
            let _ = tx.send(Report::Ingested {
                points,
                start,
                end: Instant::now(),
            });
        }
        client.complete(&grant.lease_id).await?;
        let _ = tx.send(Report::Completed {
            chain_id: grant.chain_id,
        });
    }
}

/// A real server on a loopback port with a temporary data dir, in this process, and its store
/// for seeding: what the benches measure against.
pub(super) struct InProcessServer {
    pub url: String,
    pub store: Store,
    shutdown: CancellationToken,
    served: tokio::task::JoinHandle<Result<(), icod_server::StartError>>,
    _dir: tempfile::TempDir,
}

impl InProcessServer {
    pub async fn start(admin: &str, database: &BenchDatabase) -> anyhow::Result<Self> {
        let dir = tempfile::tempdir().context("creating a data directory")?;
        let config = Config {
            bind: "127.0.0.1:0".parse().expect("a valid address"),
            data_dir: dir.path().to_path_buf(),
            database_url: database.url.clone(),
            admin_token: Some(admin.to_string()),
            ..Config::default()
        };
        let app = Application::build(config).await?;
        let url = format!("http://{}", app.local_addr());
        // N.B. the server's own store: a second one, as before, seeded through a pool of its
        // own, and the server's sweeper starved on SQLite's lock meanwhile ("database is
        // locked", issue 19).
        let store = app.store();
        let shutdown = CancellationToken::new();
        let served = {
            let s = shutdown.clone();
            tokio::spawn(async move { app.run_until(async move { s.cancelled().await }).await })
        };
        Ok(InProcessServer {
            url,
            store,
            shutdown,
            served,
            _dir: dir,
        })
    }

    pub async fn stop(self) -> anyhow::Result<()> {
        self.shutdown.cancel();
        self.served.await.context("the server task panicked")??;
        Ok(())
    }
}

pub(super) fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

pub fn run(args: OrchestratorArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.workers >= 1, "--workers must be at least 1");
    anyhow::ensure!(args.stages >= 1, "--stages must be at least 1");
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let results = runtime.block_on(bench(&args))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&results)?);
    } else {
        println!("workers                 {}", results.workers);
        println!(
            "stages timed            {} (after {} untimed)",
            results.stages, results.warmup
        );
        println!("ready → grant p50       {:.2} ms", results.grant_p50_ms);
        println!("ready → grant p99       {:.2} ms", results.grant_p99_ms);
        println!("ready → grant max       {:.2} ms", results.grant_max_ms);
        println!(
            "submit round trip       p50 {:.2} ms, p99 {:.2} ms",
            results.submit_p50_ms, results.submit_p99_ms
        );
        println!(
            "metric ingestion        {:.0} points/s ({} points in {:.2} s)",
            results.ingest_points_per_second, results.ingest_points, results.ingest_seconds
        );
    }
    Ok(())
}

async fn bench(args: &OrchestratorArgs) -> anyhow::Result<Results> {
    let admin = "icod-bench-orchestrator-admin".to_string();
    let server = InProcessServer::start(&admin, &args.database).await?;
    let (url, store) = (server.url.clone(), &server.store);
    let token = store
        .create_token("bench workers", Role::Worker)
        .await?
        .token;
    let admin_client = Client::new(&url, &admin)?;
    let (tx, mut rx) = mpsc::unbounded_channel();
    let (ingest_tx, ingest_rx) = tokio::sync::watch::channel(false);
    let stop = CancellationToken::new();
    let mut workers = Vec::new();
    for i in 0..args.workers {
        workers.push(tokio::spawn(worker(
            Client::new(&url, &token)?,
            format!("bench-w{i}"),
            args.batches,
            tx.clone(),
            ingest_rx.clone(),
            stop.clone(),
        )));
    }
    drop(tx);
    // Let every worker register and enter its long poll before the first stage.
    tokio::time::sleep(Duration::from_millis(300)).await;

    let mut latencies = Vec::with_capacity(args.stages);
    let mut submits = Vec::with_capacity(args.stages);
    for i in 0..args.warmup + args.stages {
        let sent = Instant::now();
        let chain = admin_client.submit(&spec(i)?).await?;
        submits.push(sent.elapsed().as_secs_f64() * 1000.0);
        let mut granted = None;
        loop {
            match rx.recv().await.context("the simulated workers stopped")? {
                Report::Granted { chain_id, at } if chain_id == chain.chain.id => {
                    granted = Some(at)
                }
                Report::Completed { chain_id } if chain_id == chain.chain.id => break,
                _ => {}
            }
        }
        let at = granted.context("a completion without a grant")?;
        if i < args.warmup {
            submits.pop();
            continue;
        }
        latencies.push((at - sent).as_secs_f64() * 1000.0);
    }

    ingest_tx.send_replace(true);
    for i in 0..args.workers {
        admin_client
            .submit(&spec(args.warmup + args.stages + i)?)
            .await?;
    }
    let (mut points, mut first, mut last) = (0, None::<Instant>, None::<Instant>);
    let mut done = 0;
    while done < args.workers {
        match rx.recv().await.context("the simulated workers stopped")? {
            Report::Ingested {
                points: n,
                start,
                end,
            } => {
                points += n;
                first = Some(first.map_or(start, |f| f.min(start)));
                last = Some(last.map_or(end, |l| l.max(end)));
            }
            Report::Completed { .. } => done += 1,
            Report::Granted { .. } => {}
        }
    }
    stop.cancel();
    for w in workers {
        w.await.context("a simulated worker panicked")??;
    }
    server.stop().await?;

    latencies.sort_by(f64::total_cmp);
    submits.sort_by(f64::total_cmp);
    let seconds = match (first, last) {
        (Some(f), Some(l)) => (l - f).as_secs_f64(),
        _ => 0.0,
    };
    Ok(Results {
        workers: args.workers,
        stages: args.stages,
        warmup: args.warmup,
        grant_p50_ms: percentile(&latencies, 0.5),
        grant_p99_ms: percentile(&latencies, 0.99),
        grant_max_ms: *latencies.last().expect("at least one stage"),
        submit_p50_ms: percentile(&submits, 0.5),
        submit_p99_ms: percentile(&submits, 0.99),
        ingest_points: points,
        ingest_seconds: seconds,
        ingest_points_per_second: if seconds > 0.0 {
            points as f64 / seconds
        } else {
            0.0
        },
    })
}
