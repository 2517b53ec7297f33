pub mod env;
pub mod eval;
pub mod kd;
pub mod model;
pub mod train;

/// Where the unit tests find real R2R data; the same file the integration tests use.
#[cfg(test)]
#[path = "../tests/common/r2r_data.rs"]
mod r2r_data;
