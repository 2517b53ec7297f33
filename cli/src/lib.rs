//! `icod`: one binary, many roles, one subcommand each.
//!
//! The command line lives in this library so that the binary (`src/main.rs`) and the
//! process-level tests' copy of it (the `icod-tests` package) run the same program.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd;

/// Interactive Chain-of-Distillation for vision-and-language navigation.
#[derive(Debug, Parser)]
// N.B. `bin_name` keeps usage lines naming `icod` whatever the executable file is called.
#[command(name = "icod", bin_name = "icod", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Create and check R2R-format datasets.
    #[command(subcommand)]
    Dataset(cmd::dataset::DatasetCommand),
    /// Score trajectories, baselines or trained checkpoints with R2R's metrics.
    #[command(subcommand)]
    Eval(cmd::eval::EvalCommand),
    /// Run a chain in this process, no server (resumable: run again with the same --out).
    Run(cmd::run::RunArgs),
    /// Layers, width, parameters and GFLOPs of every model of a chain.
    Profile(cmd::profile::ProfileArgs),
    /// Write a trained model for other code: `--to pytorch`, a state_dict under VLN-DUET's names.
    Export(cmd::export::ExportArgs),
    /// Measure speed on this CPU.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
    /// The orchestrator: chains, stages, leases, checkpoints and metrics over HTTP.
    Server(cmd::server::ServerArgs),
    /// Create, revoke and list the server's API tokens (works on its database directly).
    #[command(subcommand)]
    Token(cmd::server::TokenCommand),
    /// Lease stages from a server and train them on this machine.
    Worker(cmd::worker::WorkerArgs),
    /// Submit a chain spec to a server; prints the chain's id.
    Submit(cmd::client::SubmitArgs),
    /// The server's newest chains.
    Chains(cmd::client::ChainsArgs),
    /// One chain and its stages.
    Chain(cmd::client::ChainArgs),
    /// Cancel a chain: its running stages stop at their next heartbeat.
    Cancel(cmd::client::ChainArgs),
    /// Queue a chain's failed stages again, with a fresh set of attempts.
    Retry(cmd::client::ChainArgs),
    /// Download the best checkpoint of one model of a chain (sha256 verified).
    Fetch(cmd::client::FetchArgs),
    /// The workers registered with a server: host, cores, memory, version, last seen.
    Workers(cmd::client::WorkersArgs),
    /// Follow a chain live until it ends (exit code 0 when it succeeded, 1 when not).
    Watch(cmd::watch::WatchArgs),
    /// The report tables of `icod run` for a chain on a server.
    Report(cmd::remote_report::ReportArgs),
    /// The paper's ablation tables (Table 4, weightings, β, KD kinds) from chains on a server.
    Compare(cmd::compare::CompareArgs),
    /// A server and workers on this machine running the demo chain, watched to its report.
    Demo(cmd::demo::DemoArgs),
}

/// Parses the process's arguments, runs the subcommand, and turns its error into exit code 2.
pub fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("ICOD_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Dataset(c) => cmd::dataset::run(c),
        Command::Eval(c) => cmd::eval::run(c),
        Command::Run(a) => cmd::run::run(a),
        Command::Profile(a) => cmd::profile::run(a),
        Command::Export(a) => cmd::export::run(a),
        Command::Bench(c) => cmd::bench::run(c),
        Command::Server(a) => cmd::server::run_server(a),
        Command::Token(c) => cmd::server::run_token(c),
        Command::Worker(a) => cmd::worker::run(a),
        Command::Submit(a) => cmd::client::submit(a),
        Command::Chains(a) => cmd::client::chains(a),
        Command::Chain(a) => cmd::client::chain(a),
        Command::Cancel(a) => cmd::client::cancel(a),
        Command::Retry(a) => cmd::client::retry(a),
        Command::Fetch(a) => cmd::client::fetch(a),
        Command::Workers(a) => cmd::client::workers(a),
        Command::Watch(a) => cmd::watch::run(a),
        Command::Report(a) => cmd::remote_report::run(a),
        Command::Compare(a) => cmd::compare::run(a),
        Command::Demo(a) => cmd::demo::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // A closed pipe (`icod … | head`) is not a failure.
            if err.chain().any(|e| {
                e.downcast_ref::<std::io::Error>()
                    .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            }) {
                return ExitCode::SUCCESS;
            }
            eprintln!("error: {err:#}");
            ExitCode::from(2)
        }
    }
}
