//! icod's wire contract: the types the server, the workers and the CLI exchange, and their
//! validation. Nothing here trains or talks to the network.

pub mod agent;
pub mod checkpoint;
pub mod compare;
pub mod evaluation;
pub mod flops;
pub mod kd;
pub mod lease;
pub mod metric;
pub mod placement;
pub mod spec;
#[cfg(feature = "sqlx")]
pub mod sql;
pub mod stage;
pub mod status;
pub mod views;
