//! Helpers shared by subcommands: reading specs, finding datasets, the cache directory, the
//! server options of the client commands and their async runtime.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use icod_api::spec::ChainSpec;
use icod_distill::env::Dataset;
use icod_worker::Client;

/// Reads and validates a chain spec file (TOML).
pub fn read_spec(path: &Path) -> anyhow::Result<ChainSpec> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    ChainSpec::from_toml(&text).with_context(|| format!("{}", path.display()))
}

/// `dir` made absolute against the current directory, so what is printed and handed to child
/// processes means the same from anywhere.
pub fn absolute(dir: &Path) -> anyhow::Result<PathBuf> {
    std::path::absolute(dir).with_context(|| format!("making {} absolute", dir.display()))
}

/// icod's directory in the user's data directory: `$XDG_DATA_HOME/icod`, else
/// `~/.local/share/icod` (the platform's equivalent elsewhere). An empty or relative
/// `XDG_DATA_HOME` counts as unset, as the XDG Base Directory spec says: `dirs` reads it so.
pub fn data_dir() -> anyhow::Result<PathBuf> {
    let base = dirs::data_dir().context(
        "no data directory: neither XDG_DATA_HOME nor a home directory is known (set HOME)",
    )?;
    Ok(base.join("icod"))
}

/// Where generated synthetic datasets and workers' downloads are kept between runs:
/// `$ICOD_CACHE`, else `$XDG_CACHE_HOME/icod`, else `~/.cache/icod`. Empty values count as
/// unset; the result is absolute.
pub fn cache_dir() -> anyhow::Result<PathBuf> {
    if let Some(dir) = std::env::var_os("ICOD_CACHE").filter(|v| !v.is_empty()) {
        return absolute(Path::new(&dir));
    }
    let base = dirs::cache_dir().context(
        "no cache directory: neither ICOD_CACHE, XDG_CACHE_HOME nor a home directory is known \
         (set HOME)",
    )?;
    Ok(base.join("icod"))
}

/// A dataset given as a directory, or as a chain spec whose dataset is loaded (synthetic ones
/// are generated on the fly into the cache).
pub fn dataset_from_arg(arg: &Path) -> anyhow::Result<Dataset> {
    if arg.is_file() && arg.extension().is_some_and(|e| e == "toml") {
        let spec = read_spec(arg)?;
        icod_distill::train::data::open_dataset(&spec.dataset, &cache_dir()?, Path::new("."))
    } else {
        Ok(Dataset::load(arg)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sets (or, with `None`, removes) environment variables, and puts them back when dropped.
    struct Env(Vec<(&'static str, Option<std::ffi::OsString>)>);

    impl Env {
        fn set(vars: &[(&'static str, Option<&str>)]) -> Env {
            let saved = vars
                .iter()
                .map(|(k, _)| (*k, std::env::var_os(k)))
                .collect();
            for (k, v) in vars {
                match v {
                    Some(v) => std::env::set_var(k, v),
                    None => std::env::remove_var(k),
                }
            }
            Env(saved)
        }
    }

    impl Drop for Env {
        fn drop(&mut self) {
            for (k, v) in &self.0 {
                match v {
                    Some(v) => std::env::set_var(k, v),
                    None => std::env::remove_var(k),
                }
            }
        }
    }

    /// N.B. one test for every case: the process environment is shared by the test threads,
    /// and no other test of this crate reads these variables.
    #[test]
    fn default_dirs_follow_xdg_with_empty_and_relative_values_unset() {
        let home = tempfile::tempdir().unwrap();
        let h = home.path().to_str().unwrap();
        let xdg = home.path().join("xdg");
        let x = xdg.to_str().unwrap();

        let _env = Env::set(&[
            ("HOME", Some(h)),
            ("XDG_DATA_HOME", Some("")),
            ("XDG_CACHE_HOME", Some("")),
            ("ICOD_CACHE", Some("")),
        ]);
        assert_eq!(data_dir().unwrap(), home.path().join(".local/share/icod"));
        assert_eq!(cache_dir().unwrap(), home.path().join(".cache/icod"));

        let _env = Env::set(&[("XDG_DATA_HOME", None), ("XDG_CACHE_HOME", None)]);
        assert_eq!(data_dir().unwrap(), home.path().join(".local/share/icod"));
        assert_eq!(cache_dir().unwrap(), home.path().join(".cache/icod"));

        // A relative value is ignored (the spec's rule): it was what wrote `./icod/demo`.
        let _env = Env::set(&[
            ("XDG_DATA_HOME", Some("rel")),
            ("XDG_CACHE_HOME", Some("rel")),
        ]);
        assert_eq!(data_dir().unwrap(), home.path().join(".local/share/icod"));
        assert_eq!(cache_dir().unwrap(), home.path().join(".cache/icod"));

        let _env = Env::set(&[("XDG_DATA_HOME", Some(x)), ("XDG_CACHE_HOME", Some(x))]);
        assert_eq!(data_dir().unwrap(), xdg.join("icod"));
        assert_eq!(cache_dir().unwrap(), xdg.join("icod"));

        // ICOD_CACHE wins, made absolute.
        let _env = Env::set(&[("ICOD_CACHE", Some("some/cache"))]);
        let got = cache_dir().unwrap();
        assert!(got.is_absolute(), "{}", got.display());
        assert_eq!(got, std::env::current_dir().unwrap().join("some/cache"));
    }
}

#[derive(Debug, Args)]
pub struct ServerOpts {
    /// The server's URL.
    #[arg(long, env = "ICOD_SERVER", default_value = "http://127.0.0.1:8080")]
    pub server: String,
    /// An API token (admin to submit, cancel or retry; any role to read).
    #[arg(long, env = "ICOD_TOKEN", hide_env_values = true)]
    pub token: String,
}

impl ServerOpts {
    pub fn client(&self) -> anyhow::Result<Client> {
        Ok(Client::new(&self.server, &self.token)?)
    }
}

/// Runs a client command's future to completion on a runtime of its own.
pub fn block_on<T>(f: impl std::future::Future<Output = anyhow::Result<T>>) -> anyhow::Result<T> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(f)
}
