//! `icod dataset synth` and `icod dataset check`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use icod_distill::env::synth::{generate, SynthConfig};
use icod_distill::env::Dataset;

#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Write a seeded synthetic R2R-format dataset (same seed → identical bytes).
    Synth(SynthArgs),
    /// Validate a dataset and print its statistics.
    Check(CheckArgs),
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Directory to write (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Houses for train and val_seen.
    #[arg(long)]
    houses: Option<usize>,
    /// Houses for val_unseen (never seen in train).
    #[arg(long)]
    unseen_houses: Option<usize>,
    /// Train paths per train house.
    #[arg(long)]
    paths_per_house: Option<usize>,
    /// Width of the view features.
    #[arg(long)]
    feature_dim: Option<usize>,
    /// Standard deviation of the noise added to every feature component.
    #[arg(long)]
    noise: Option<f32>,
}

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// Dataset directory (R2R_{split}.json, connectivity/, optional features/).
    dir: PathBuf,
    /// Print the statistics as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: DatasetCommand) -> anyhow::Result<()> {
    match cmd {
        DatasetCommand::Synth(args) => synth(args),
        DatasetCommand::Check(args) => check(args),
    }
}

fn synth(args: SynthArgs) -> anyhow::Result<()> {
    let defaults = SynthConfig::default();
    let cfg = SynthConfig {
        seed: args.seed,
        train_houses: args.houses.unwrap_or(defaults.train_houses),
        unseen_houses: args.unseen_houses.unwrap_or(defaults.unseen_houses),
        paths_per_house: args.paths_per_house.unwrap_or(defaults.paths_per_house),
        feature_dim: args.feature_dim.unwrap_or(defaults.feature_dim),
        noise: args.noise.unwrap_or(defaults.noise),
        ..defaults
    };
    let summary = generate(&cfg, &args.out)
        .with_context(|| format!("writing a synthetic dataset to {}", args.out.display()))?;
    println!(
        "wrote {} ({} scans, {} viewpoints; paths: {})",
        args.out.display(),
        summary.scans,
        summary.viewpoints,
        summary
            .paths_per_split
            .iter()
            .map(|(s, n)| format!("{s} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

fn check(args: CheckArgs) -> anyhow::Result<()> {
    let dataset = Dataset::load(&args.dir)?;
    let stats = dataset.stats();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&stats)?);
        return Ok(());
    }
    println!("dataset      {}", args.dir.display());
    println!("fingerprint  {}", stats.fingerprint);
    println!("scans        {}", stats.scans);
    println!("viewpoints   {} ({} edges)", stats.viewpoints, stats.edges);
    println!("vocabulary   {}", stats.vocab_size);
    match stats.feature_dim {
        Some(d) => println!("features     {d}-d, 36 views"),
        None => println!("features     no features"),
    }
    println!();
    println!(
        "{:<12} {:>6} {:>9} {:>6} {:>10} {:>11} {:>11}",
        "split", "paths", "episodes", "scans", "path (m)", "path steps", "instr words"
    );
    for s in &stats.splits {
        println!(
            "{:<12} {:>6} {:>9} {:>6} {:>10.2} {:>11.2} {:>11.1}",
            s.name,
            s.paths,
            s.episodes,
            s.scans,
            s.mean_path_m,
            s.mean_path_steps,
            s.mean_instruction_words
        );
    }
    Ok(())
}
