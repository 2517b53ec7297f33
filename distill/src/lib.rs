pub mod env;
pub mod eval;
pub mod kd;
pub mod model;
pub mod train;
