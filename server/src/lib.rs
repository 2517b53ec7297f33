//! icod-server: the orchestrator. It keeps chains, their stages, leases, checkpoints and
//! metrics in SQLite or PostgreSQL, and hands stages to pulling workers under leases (docs/architecture.md,
//! "Leases, attempts and fencing").
//!
//! Layout: [`routes`] (thin handlers) → [`store`] (every SQL statement) and [`blobs`]
//! (checkpoint bytes on disk or in a bucket); [`error`] renders every failure as one JSON shape; [`auth`]
//! checks bearer tokens; [`sweeper`] expires leases; [`events`] carries status changes to SSE
//! subscribers, and [`relay`] carries them between servers on a shared PostgreSQL; [`dashboard`] is the web UI at `/`; [`startup`] wires it together. The stage
//! cache lives in [`store::cache`].

pub mod auth;
pub mod blobs;
pub mod clock;
pub mod config;
pub mod dashboard;
pub mod error;
pub mod events;
pub mod relay;
pub mod routes;
pub mod startup;
pub mod state;
pub mod store;
pub mod sweeper;

pub use config::Config;
pub use routes::{app, openapi_document};
pub use startup::{shutdown_signal, Application, StartError};
