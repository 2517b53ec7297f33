//! Helpers shared by subcommands: reading specs, finding datasets, the cache directory.

use std::path::{Path, PathBuf};

use anyhow::Context;
use icod_api::spec::ChainSpec;
use icod_distill::env::Dataset;

/// Reads and validates a chain spec file (TOML).
pub fn read_spec(path: &Path) -> anyhow::Result<ChainSpec> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    ChainSpec::from_toml(&text).with_context(|| format!("{}", path.display()))
}

/// Where generated synthetic datasets are kept between runs: `$ICOD_CACHE`, else
/// `$XDG_CACHE_HOME/icod`, else `~/.cache/icod`.
pub fn cache_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("ICOD_CACHE") {
        return PathBuf::from(dir);
    }
    if let Some(dir) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(dir).join("icod");
    }
    match std::env::var_os("HOME") {
        Some(home) => PathBuf::from(home).join(".cache/icod"),
        None => std::env::temp_dir().join("icod-cache"),
    }
}

/// A dataset given as a directory, or as a chain spec whose dataset is loaded (synthetic ones
/// are generated on the fly into the cache).
pub fn dataset_from_arg(arg: &Path) -> anyhow::Result<Dataset> {
    if arg.is_file() && arg.extension().is_some_and(|e| e == "toml") {
        let spec = read_spec(arg)?;
        icod_distill::train::data::open_dataset(&spec.dataset, &cache_dir(), Path::new("."))
    } else {
        Ok(Dataset::load(arg)?)
    }
}
