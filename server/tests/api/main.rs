//! Tests against a real server on loopback (issue 5), one binary with a module per area.

mod auth;
mod bad_input;
mod cache;
mod chains;
mod checkpoints;
mod contract;
mod dashboard;
mod engines;
mod evaluations;
mod fleet;
mod helpers;
mod holders;
mod leasing;
mod metrics;
mod observability;
mod openapi;
mod placement;
mod restart;
mod upgrade;
mod weights;
