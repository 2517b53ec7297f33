//! The checkpoints a stage writes, one enum for the trainer that writes them, the worker that
//! uploads them, the server that stores them and the CLI that lists them, and the one place
//! their file names are made.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Which checkpoint of a stage a file is. On the wire and in file names: `resume`, `best`,
/// `last`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "lowercase")]
pub enum CheckpointKind {
    /// Weights, optimizer moments, step, RNG and data cursor: continues the same run.
    Resume,
    /// The best model so far by the stage's validation rule.
    Best,
    /// The model at the end of the stage.
    Last,
}

impl CheckpointKind {
    pub const ALL: [CheckpointKind; 3] = [
        CheckpointKind::Resume,
        CheckpointKind::Best,
        CheckpointKind::Last,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            CheckpointKind::Resume => "resume",
            CheckpointKind::Best => "best",
            CheckpointKind::Last => "last",
        }
    }

    /// The file this checkpoint of `model` has in a stage directory:
    /// `{model}.{kind}.safetensors`.
    pub fn file_name(self, model: &str) -> String {
        format!("{model}.{}.safetensors", self.as_str())
    }
}

impl fmt::Display for CheckpointKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A checkpoint kind that is none of `resume`, `best`, `last`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown checkpoint kind {0:?}: expected resume, best or last")]
pub struct UnknownCheckpointKind(pub String);

impl FromStr for CheckpointKind {
    type Err = UnknownCheckpointKind;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        CheckpointKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| UnknownCheckpointKind(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_text_json_and_file_names() {
        for kind in CheckpointKind::ALL {
            assert_eq!(kind.to_string().parse::<CheckpointKind>(), Ok(kind));
            let json = serde_json::to_string(&kind).unwrap();
            assert_eq!(json, format!("\"{kind}\""));
            assert_eq!(serde_json::from_str::<CheckpointKind>(&json).unwrap(), kind);
        }
        assert_eq!(
            CheckpointKind::Resume.file_name("L"),
            "L.resume.safetensors"
        );
        assert_eq!(
            CheckpointKind::Best.file_name("tiny-b"),
            "tiny-b.best.safetensors"
        );
    }

    #[test]
    fn an_unknown_kind_is_named_in_the_error() {
        let err = "latest".parse::<CheckpointKind>().unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown checkpoint kind \"latest\": expected resume, best or last"
        );
        assert!(serde_json::from_str::<CheckpointKind>("\"Best\"").is_err());
    }
}
