//! A stage's working directory: the one place that names the files a stage writes and reads
//! there (issue 16), for the runners, the worker that uploads them and `icod run`.

use std::path::{Path, PathBuf};

use super::reporter::CheckpointKind;

/// The directory a stage runs in. Per model it holds `{model}.best.safetensors`,
/// `{model}.last.safetensors` and `{model}.resume.safetensors` ([`CheckpointKind::file_name`]),
/// and, when validation runs elsewhere, `{model}.candidate.safetensors`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageDir {
    root: PathBuf,
}

impl StageDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    pub fn path(&self) -> &Path {
        &self.root
    }

    /// Where the `kind` checkpoint of `model` is written.
    pub fn checkpoint(&self, model: &str, kind: CheckpointKind) -> PathBuf {
        self.root.join(kind.file_name(model))
    }

    /// Where a candidate of `model` to be validated elsewhere is written (each overwrites the
    /// one before: the reporter has sent that one by then).
    pub fn candidate(&self, model: &str) -> PathBuf {
        self.root.join(format!("{model}.candidate.safetensors"))
    }

    /// `model`'s resume checkpoint, when there is one to continue from.
    pub fn existing_resume(&self, model: &str) -> Option<PathBuf> {
        let path = self.checkpoint(model, CheckpointKind::Resume);
        path.is_file().then_some(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_are_named_by_model_and_kind_and_resume_only_when_present() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = StageDir::new(tmp.path());
        assert_eq!(
            dir.checkpoint("B", CheckpointKind::Best),
            tmp.path().join("B.best.safetensors")
        );
        assert_eq!(
            dir.checkpoint("B", CheckpointKind::Last),
            tmp.path().join("B.last.safetensors")
        );
        assert_eq!(dir.existing_resume("B"), None);
        std::fs::write(tmp.path().join("B.resume.safetensors"), b"x").unwrap();
        assert_eq!(
            dir.existing_resume("B"),
            Some(tmp.path().join("B.resume.safetensors"))
        );
        assert_eq!(dir.existing_resume("M"), None);
        assert_eq!(
            dir.candidate("S"),
            tmp.path().join("S.candidate.safetensors")
        );
    }
}
