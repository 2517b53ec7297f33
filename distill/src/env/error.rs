//! Errors of the navigation environment: every one names the file, the key and the reason,
//! because a researcher pointing icod at a 2 GB feature file needs to know *which* viewpoint is
//! missing, not that "something failed".

use std::path::PathBuf;

/// Anything that can go wrong while reading or checking a dataset.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: malformed JSON at line {line}, column {column}: {message}")]
    Json {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: path {path_id} goes through viewpoint {viewpoint}, which the graph of scan {scan} lacks")]
    UnknownViewpoint {
        path: PathBuf,
        path_id: i64,
        scan: String,
        viewpoint: String,
    },
    #[error("{path}: scan {scan} (used by path {path_id}) has no connectivity file")]
    UnknownScan {
        path: PathBuf,
        path_id: i64,
        scan: String,
    },
    #[error("{path}: no features for key {key} (scan {scan}, viewpoint {viewpoint})")]
    MissingFeatures {
        path: PathBuf,
        key: String,
        scan: String,
        viewpoint: String,
    },
    #[error("{path}: features for key {key}: {message}")]
    BadFeatures {
        path: PathBuf,
        key: String,
        message: String,
    },
}

impl EnvError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EnvError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn json(path: impl Into<PathBuf>, err: serde_json::Error) -> Self {
        EnvError::Json {
            path: path.into(),
            line: err.line(),
            column: err.column(),
            message: err.to_string(),
        }
    }

    pub(crate) fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        EnvError::Invalid {
            path: path.into(),
            message: message.into(),
        }
    }
}

pub type Result<T, E = EnvError> = std::result::Result<T, E>;
