//! One module per subcommand group: each parses its arguments with clap and calls the library.

pub mod dataset;
pub mod eval;
