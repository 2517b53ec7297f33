//! The operator's commands against a server: submit, list, inspect, cancel, retry, fetch.
//! Errors from the server are shown as its message (the caller exits with code 2).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use icod_api::spec::ChainSpec;
use icod_api::views::{ChainDetail, Stage};
use icod_worker::Client;

use super::common::{block_on, read_spec, ServerOpts};

#[derive(Debug, Args)]
pub struct SubmitArgs {
    /// The chain spec (TOML), or a folder: every `*.toml` in it, in name order (a sweep).
    spec: PathBuf,
    /// Tag the chain(s) with this (repeatable), e.g. to `icod compare --tag` them later.
    #[arg(long = "tag")]
    tags: Vec<String>,
    /// Then follow the chain like `icod watch` (exit code 0 when it succeeds, 1 when not).
    #[arg(long)]
    watch: bool,
    #[command(flatten)]
    server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct ChainsArgs {
    /// At most this many, newest first.
    #[arg(long, default_value_t = 50)]
    limit: u32,
    #[command(flatten)]
    server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct ChainArgs {
    /// The chain's id.
    id: String,
    #[command(flatten)]
    server: ServerOpts,
}

#[derive(Debug, Args)]
pub struct FetchArgs {
    /// The chain's id.
    id: String,
    /// The model, by its name in the spec (e.g. S).
    #[arg(long)]
    model: String,
    /// Where to write the checkpoint.
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    server: ServerOpts,
}

/// What a spec's `init` is to `icod submit`: a local file to upload, or the id of something
/// the server stores already.
enum InitRef<'a> {
    File(&'a Path),
    Id,
}

fn init_ref(init: &str) -> Option<InitRef<'_>> {
    let path = Path::new(init);
    if path.is_file() {
        Some(InitRef::File(path))
    } else if uuid::Uuid::parse_str(init).is_ok() {
        Some(InitRef::Id)
    } else {
        None
    }
}

/// Every `init` names a file here (relative to the current directory) or an id: checked
/// before anything is uploaded or submitted.
fn check_local_inits(spec: &ChainSpec) -> anyhow::Result<()> {
    for (name, model) in &spec.models {
        if let Some(init) = &model.init {
            anyhow::ensure!(
                init_ref(init).is_some(),
                "models.{name}.init: {init:?} is neither a file here nor the id of a checkpoint \
                 or of weights on the server"
            );
        }
    }
    Ok(())
}

/// Uploads each local `init` file (once per submission, however many specs name it) and puts
/// the id the server returns in its place.
async fn upload_local_inits(
    client: &Client,
    spec: &mut ChainSpec,
    uploaded: &mut HashMap<PathBuf, String>,
) -> anyhow::Result<()> {
    for (name, model) in spec.models.iter_mut() {
        let Some(init) = model.init.clone() else {
            continue;
        };
        let Some(InitRef::File(path)) = init_ref(&init) else {
            continue;
        };
        let id = match uploaded.get(path) {
            Some(id) => id.clone(),
            None => {
                let file = path.to_path_buf();
                let sha =
                    tokio::task::spawn_blocking(move || icod_worker::client::sha256_file(&file))
                        .await?
                        .with_context(|| format!("models.{name}.init: reading {init}"))?;
                let weights = client
                    .upload_weights(path, &sha)
                    .await
                    .with_context(|| format!("models.{name}.init: uploading {init}"))?;
                eprintln!(
                    "models.{name}.init: uploaded {init} as weights {} ({} bytes)",
                    weights.id, weights.size
                );
                uploaded.insert(path.to_path_buf(), weights.id.clone());
                weights.id
            }
        };
        model.init = Some(id);
    }
    Ok(())
}

pub fn submit(args: SubmitArgs) -> anyhow::Result<()> {
    // Every spec is read and validated first, so a typo in one file of a folder is reported
    // with that file's name before any chain is submitted.
    let files = if args.spec.is_dir() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&args.spec)
            .with_context(|| format!("reading {}", args.spec.display()))?
            .map(|e| e.map(|e| e.path()))
            .collect::<Result<_, _>>()?;
        files.retain(|p| p.extension().is_some_and(|e| e == "toml"));
        files.sort();
        anyhow::ensure!(
            !files.is_empty(),
            "{}: no *.toml chain spec in it",
            args.spec.display()
        );
        anyhow::ensure!(
            !args.watch,
            "--watch follows one chain; submit a folder without it"
        );
        files
    } else {
        vec![args.spec.clone()]
    };
    let mut specs = Vec::with_capacity(files.len());
    for file in &files {
        let mut spec = read_spec(file)?;
        for tag in &args.tags {
            if !spec.tags.contains(tag) {
                spec.tags.push(tag.clone());
            }
        }
        spec.validate()
            .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
        check_local_inits(&spec).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
        specs.push(spec);
    }
    let client = args.server.client()?;
    block_on(async {
        let mut last = None;
        let mut uploaded = HashMap::new();
        for spec in &mut specs {
            upload_local_inits(&client, spec, &mut uploaded).await?;
            let chain = client.submit(&*spec).await?;
            eprintln!(
                "submitted chain {} ({} stages)",
                chain.chain.name,
                chain.stages.len()
            );
            println!("{}", chain.chain.id);
            eprintln!("dashboard: {}/chains/{}", client.base(), chain.chain.id);
            last = Some(chain);
        }
        let chain = last.expect("at least one spec");
        if args.watch {
            let ending =
                super::watch::watch(&client, &chain.chain.id, super::watch::Out::Stderr).await?;
            std::process::exit(ending.exit_code());
        }
        Ok(())
    })
}

pub fn chains(args: ChainsArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    block_on(async {
        let chains = client.chains(args.limit).await?;
        println!("{:<36}  {:<10}  NAME", "ID", "STATUS");
        for c in chains {
            println!("{:<36}  {:<10}  {}", c.id, c.status, c.name);
        }
        Ok(())
    })
}

#[derive(Debug, Args)]
pub struct WorkersArgs {
    #[command(flatten)]
    server: ServerOpts,
}

pub fn workers(args: WorkersArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    block_on(async {
        let workers = client.workers().await?;
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as i64);
        println!(
            "{:<36}  {:<16}  {:<16}  {:>5}  {:>9}  {:<8}  {:<12}  LABELS",
            "ID", "NAME", "HOST", "CORES", "MEMORY", "VERSION", "LAST SEEN"
        );
        let dash = || "-".to_string();
        for w in workers {
            let labels = icod_api::placement::label_texts(&w.labels);
            println!(
                "{:<36}  {:<16}  {:<16}  {:>5}  {:>9}  {:<8}  {:<12}  {}",
                w.id,
                w.name,
                w.host.unwrap_or_else(dash),
                w.cores.map_or_else(dash, |c| c.to_string()),
                w.memory_mib.map_or_else(dash, |m| format!("{m} MiB")),
                w.version.unwrap_or_else(dash),
                format!("{:.0} s ago", (now - w.last_seen_at).max(0) as f64 / 1000.0),
                labels.join(" ")
            );
        }
        Ok(())
    })
}

fn print_chain(c: &ChainDetail) {
    println!(
        "chain {} ({}): {}",
        c.chain.id, c.chain.name, c.chain.status
    );
    println!(
        "{:<12}  {:<10}  {:>7}  {:>8}  {:>8}  ERROR / WAITING",
        "STAGE", "STATUS", "ATTEMPT", "FAILURES", "SECONDS"
    );
    for s in &c.stages {
        let secs = match (s.started_at, s.finished_at) {
            (Some(a), Some(b)) => format!("{:.1}", (b - a) as f64 / 1000.0),
            _ => "-".into(),
        };
        let mut status = s.status.to_string();
        if s.cached_from.is_some() {
            status.push_str(" (cached)");
        }
        println!(
            "{:<12}  {:<10}  {:>7}  {:>8}  {:>8}  {}",
            s.name,
            status,
            s.attempt,
            s.failures,
            secs,
            s.last_error
                .as_deref()
                .or(s.waiting.as_deref())
                .unwrap_or("")
        );
    }
    // N.B. after a blank line: scripts read the table up to it.
    let placed: Vec<&Stage> = c.stages.iter().filter(|s| !s.requires.is_empty()).collect();
    if !placed.is_empty() {
        println!();
        for s in placed {
            let needs: Vec<String> = s.requires.iter().map(ToString::to_string).collect();
            println!("{} needs a worker with {}", s.name, needs.join(", "));
        }
    }
    // Validation as its own jobs (issue 19): each candidate × split, where and how it went.
    let evaluated: Vec<&Stage> = c
        .stages
        .iter()
        .filter(|s| !s.evaluations.is_empty())
        .collect();
    if !evaluated.is_empty() {
        println!();
        println!(
            "{:<12}  {:<6}  {:>9}  {:<10}  {:<9}  {:<12}  {:>6}  {:>6}",
            "EVALUATES", "MODEL", "ITERATION", "SPLIT", "STATUS", "WORKER", "SR", "SPL"
        );
        for s in evaluated {
            for e in &s.evaluations {
                let score = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
                println!(
                    "{:<12}  {:<6}  {:>9}  {:<10}  {:<9}  {:<12}  {:>6}  {:>6}",
                    s.name,
                    e.model,
                    e.iteration,
                    e.split,
                    e.status.as_str(),
                    // N.B. a reused evaluation ran nowhere: its scores are an earlier one's.
                    match (&e.reused_from, &e.worker) {
                        (Some(_), _) => "(reused)",
                        (None, worker) => worker.as_deref().unwrap_or("-"),
                    },
                    score(e.sr),
                    score(e.spl)
                );
            }
            if let Some(why) = s.evaluations.iter().find_map(|e| e.waiting.as_deref()) {
                println!("{:<12}  {why}", s.name);
            }
        }
    }
}

pub fn chain(args: ChainArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    block_on(async {
        print_chain(&client.chain(&args.id).await?);
        Ok(())
    })
}

pub fn cancel(args: ChainArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    block_on(async {
        print_chain(&client.cancel(&args.id).await?);
        Ok(())
    })
}

pub fn retry(args: ChainArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    block_on(async {
        print_chain(&client.retry(&args.id).await?);
        Ok(())
    })
}

pub fn fetch(args: FetchArgs) -> anyhow::Result<()> {
    let client = args.server.client()?;
    block_on(async {
        // The server's models table names the checkpoint the chain hands on for each model.
        let chain = client.chain_report(&args.id).await?;
        let c = chain
            .report
            .models
            .iter()
            .find(|m| m.model == args.model)
            .map(|m| m.checkpoint.clone())
            .with_context(|| {
                format!(
                    "no succeeded stage of chain {} has a checkpoint of model {}",
                    chain.detail.chain.id, args.model
                )
            })?;
        client
            .download_checkpoint(&c.id, &c.sha256, &args.output)
            .await?;
        eprintln!(
            "{}: {} checkpoint of {} from stage {} ({} bytes, sha256 {})",
            args.output.display(),
            c.kind,
            c.model,
            c.stage_id,
            c.size,
            c.sha256
        );
        Ok(())
    })
}
