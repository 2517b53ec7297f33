//! One module per subcommand group: each parses its arguments with clap and calls the library.

pub mod bench;
pub mod bench_dashboard;
pub mod bench_orchestrator;
pub mod bench_submit;
pub mod bench_train;
pub mod client;
pub mod common;
pub mod compare;
pub mod dataset;
pub mod demo;
pub mod eval;
pub mod export;
pub mod profile;
pub mod remote_report;
pub mod report;
pub mod run;
pub mod server;
pub mod watch;
pub mod worker;
