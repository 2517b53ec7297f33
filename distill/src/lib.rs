pub mod env;
pub mod eval;
pub mod model;
pub mod train;
