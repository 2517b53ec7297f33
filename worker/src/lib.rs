//! icod's worker and HTTP client. The worker pulls stages from the server, trains them with
//! `icod-distill` on a blocking thread (and, when idle, scores other stages' candidates), and reports metrics and checkpoints back; the client is
//! shared with the CLI's operator commands.

pub mod client;
mod costs;
mod datasets;
mod evaluate;
mod heartbeat;
mod job;
mod reporter;
mod retry;
mod transfer;
pub mod worker;

pub use client::{Client, ClientError};
pub use worker::{run_worker, WorkerError, WorkerOptions};
