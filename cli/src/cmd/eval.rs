//! `icod eval`: R2R's metrics for a submission file or a baseline agent.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use icod_distill::env::dataset::{connectivity_file, load_graphs, read_annotations};
use icod_distill::env::Dataset;
use icod_distill::eval::{
    self, episode_references, evaluate, read_submission, run_baseline, write_submission, Baseline,
    Coverage, Summary,
};

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Score an R2R submission file ([{instr_id, trajectory: [[viewpoint, heading, elevation], …]}])
    /// against annotations: NE, SR, OSR, SPL, TL, nDTW, sDTW over every episode.
    Trajectories(TrajectoriesArgs),
    /// Run a baseline agent (stop, random walk, shortest path) on a dataset split and score it.
    Baseline(BaselineArgs),
    /// Roll out a trained model checkpoint (greedy) on a dataset split and score it.
    Checkpoint(CheckpointArgs),
}

#[derive(Debug, Args)]
pub struct CheckpointArgs {
    /// A model checkpoint written by `icod run` (`*.best.safetensors`, `*.last.safetensors`).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: PathBuf,
    /// A dataset directory, or a chain spec (TOML) whose dataset is used (synthetic ones are
    /// generated on the fly).
    #[arg(long, value_name = "DIR|SPEC")]
    pub dataset: PathBuf,
    /// The split to run on, e.g. val_unseen.
    #[arg(long)]
    pub split: String,
    /// Print one JSON object {episodes, ne, sr, osr, spl, tl, ndtw, sdtw}.
    #[arg(long)]
    pub json: bool,
    /// Also write the rollouts as an R2R submission file.
    #[arg(long, value_name = "OUT")]
    pub trajectories: Option<PathBuf>,
    /// Replace every instruction by padding: how well does the agent do without reading?
    #[arg(long)]
    pub no_instructions: bool,
    /// Episodes per rollout batch.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
}

#[derive(Debug, Args)]
pub struct TrajectoriesArgs {
    /// Directory of `{scan}_connectivity.json` files.
    #[arg(long, value_name = "DIR")]
    pub connectivity: PathBuf,
    /// R2R annotation file (`R2R_{split}.json`); every episode in it must have a trajectory.
    #[arg(long, value_name = "FILE")]
    pub annotations: PathBuf,
    /// The submission file to score.
    #[arg(long, value_name = "FILE")]
    pub trajectories: PathBuf,
    /// Print one JSON object {episodes, ne, sr, osr, spl, tl, ndtw, sdtw} (rates as fractions).
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AgentKind {
    /// Stays at the start.
    Stop,
    /// Seeded uniform random walk over neighbours and stopping, at most 15 moves.
    Random,
    /// Follows a shortest path to the goal.
    Shortest,
}

#[derive(Debug, Args)]
pub struct BaselineArgs {
    /// An R2R-format dataset directory (R2R_{split}.json, connectivity/).
    #[arg(long, value_name = "DIR")]
    pub dataset: PathBuf,
    /// The split to run on, e.g. val_unseen.
    #[arg(long)]
    pub split: String,
    #[arg(long, value_enum)]
    pub agent: AgentKind,
    /// Seed of the random walk.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object {episodes, ne, sr, osr, spl, tl, ndtw, sdtw} (rates as fractions).
    #[arg(long)]
    pub json: bool,
    /// Also write the agent's trajectories as an R2R submission file.
    #[arg(long, value_name = "OUT")]
    pub trajectories: Option<PathBuf>,
}

pub fn run(cmd: EvalCommand) -> anyhow::Result<()> {
    match cmd {
        EvalCommand::Trajectories(args) => trajectories(args),
        EvalCommand::Baseline(args) => baseline(args),
        EvalCommand::Checkpoint(args) => checkpoint(args),
    }
}

fn trajectories(args: TrajectoriesArgs) -> anyhow::Result<()> {
    let records = read_annotations(&args.annotations)?;
    let references = eval::references(&records);
    // Check every scan has a graph first, so the error names the annotation that needs it.
    for r in &records {
        let file = connectivity_file(&args.connectivity, &r.scan);
        if !file.is_file() {
            anyhow::bail!(
                "{}: scan {} (used by path {}) has no connectivity file {}",
                args.annotations.display(),
                r.scan,
                r.path_id,
                file.display()
            );
        }
    }
    let graphs = load_graphs(&args.connectivity, records.iter().map(|r| r.scan.as_str()))?;
    let submission = read_submission(&args.trajectories)?;
    let evaluation = evaluate(&references, &graphs, &submission, Coverage::All)
        .with_context(|| args.trajectories.display().to_string())?;
    let title = args.trajectories.display().to_string();
    print_summary(&evaluation.summary, args.json, &title)
}

fn baseline(args: BaselineArgs) -> anyhow::Result<()> {
    let dataset = Dataset::load(&args.dataset)?;
    let references = episode_references(dataset.split(&args.split)?);
    let agent = match args.agent {
        AgentKind::Stop => Baseline::Stop,
        AgentKind::Random => Baseline::Random { seed: args.seed },
        AgentKind::Shortest => Baseline::Shortest,
    };
    let submission = run_baseline(agent, &references, dataset.graphs())?;
    if let Some(out) = &args.trajectories {
        write_submission(out, &submission)?;
    }
    let evaluation = evaluate(&references, dataset.graphs(), &submission, Coverage::All)?;
    let seed = match agent {
        Baseline::Random { seed } => format!(" (seed {seed})"),
        _ => String::new(),
    };
    let title = format!(
        "{} agent{seed} on {} of {}",
        agent.name(),
        args.split,
        args.dataset.display()
    );
    print_summary(&evaluation.summary, args.json, &title)
}

fn checkpoint(args: CheckpointArgs) -> anyhow::Result<()> {
    use icod_distill::train::checkpoint::load_model;
    use icod_distill::train::validation::evaluate_split;
    let model = load_model(&args.checkpoint)?;
    let dataset = super::common::dataset_from_arg(&args.dataset)?;
    // Read instructions with the tokenizer the model was trained with.
    let dataset = dataset
        .for_model(model.vocab_json.as_deref())
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.checkpoint.display()))?;
    if let Some(f) = dataset.features() {
        anyhow::ensure!(
            f.dim() == model.config.feat_dim,
            "{}: the model reads {}-d features, the dataset has {}-d",
            args.checkpoint.display(),
            model.config.feat_dim,
            f.dim()
        );
    }
    let (summary, trajectories) = evaluate_split(
        &model.agent,
        &dataset,
        &args.split,
        args.batch,
        0,
        args.no_instructions,
    )?;
    if let Some(out) = &args.trajectories {
        write_submission(out, &trajectories)?;
    }
    let title = format!(
        "{} on {} of {}{}",
        args.checkpoint.display(),
        args.split,
        args.dataset.display(),
        if args.no_instructions {
            " (no instructions)"
        } else {
            ""
        }
    );
    print_summary(&summary, args.json, &title)
}

fn print_summary(s: &Summary, json: bool, title: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if json {
        writeln!(out, "{}", serde_json::to_string(s)?)?;
    } else {
        writeln!(out, "{title}: {} episodes", s.episodes)?;
        let rows: [(&str, String, &str); 7] = [
            ("NE", format!("{:.3} m", s.ne), "navigation error"),
            ("SR", pct(s.sr), "success rate (NE < 3 m)"),
            ("OSR", pct(s.osr), "oracle success rate"),
            ("SPL", pct(s.spl), "success weighted by path length"),
            ("TL", format!("{:.3} m", s.tl), "trajectory length"),
            ("nDTW", pct(s.ndtw), "normalised dynamic time warping"),
            ("sDTW", pct(s.sdtw), "success weighted by nDTW"),
        ];
        for (name, value, what) in rows {
            writeln!(out, "  {name:<5} {value:>9}   {what}")?;
        }
    }
    Ok(())
}

fn pct(x: f64) -> String {
    format!("{:.2} %", 100.0 * x)
}
