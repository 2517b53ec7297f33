//! How a stage runner talks to whoever runs it. The runner knows nothing of HTTP: the worker's
//! reporter sends metrics and checkpoints to the server, the local runner's writes them to disk,
//! the tests' keeps them in memory.

use std::path::{Path, PathBuf};

pub use icod_api::checkpoint::CheckpointKind;

/// One scalar measurement at an iteration.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MetricPoint {
    pub iteration: usize,
    pub key: String,
    pub value: f64,
}

impl MetricPoint {
    /// Points of one iteration from `(key, value)` pairs, in their order.
    pub fn at<K: Into<String>>(
        iteration: usize,
        pairs: impl IntoIterator<Item = (K, f64)>,
    ) -> Vec<MetricPoint> {
        pairs
            .into_iter()
            .map(|(key, value)| MetricPoint {
                iteration,
                key: key.into(),
                value,
            })
            .collect()
    }
}

/// The runner's side of a stage.
pub trait Reporter {
    /// A batch of measurements (losses, λ, γ, validation metrics).
    fn metrics(&mut self, points: &[MetricPoint]) -> anyhow::Result<()>;
    /// A checkpoint file the runner has written; the reporter may copy or upload it.
    fn checkpoint(
        &mut self,
        model: &str,
        kind: CheckpointKind,
        iteration: usize,
        file: &Path,
    ) -> anyhow::Result<()>;
    /// Whether validation runs elsewhere (issue 19): the trainer then validates nothing itself
    /// and hands each model it would have validated to [`Reporter::candidate`] instead; the
    /// best checkpoint is chosen where the scores arrive (the server), and the stage's own
    /// outcome hands on its last checkpoint.
    fn validates_elsewhere(&self) -> bool {
        false
    }
    /// A candidate checkpoint of `model` at `iteration`, to be scored on `splits` elsewhere.
    /// Only called when [`Reporter::validates_elsewhere`].
    fn candidate(
        &mut self,
        model: &str,
        _iteration: usize,
        _file: &Path,
        _splits: &[String],
    ) -> anyhow::Result<()> {
        anyhow::bail!("{model}: this reporter does not take candidates (not implemented)")
    }
    /// Iterations done of total, for progress bars.
    fn progress(&mut self, _done: usize, _total: usize) {}
    /// Whether to stop now (cancelled, lease lost). Checked every iteration.
    fn should_stop(&mut self) -> bool {
        false
    }
}

/// Keeps everything in memory: for tests and for callers that read the results afterwards.
#[derive(Debug, Default)]
pub struct MemoryReporter {
    pub points: Vec<MetricPoint>,
    pub checkpoints: Vec<(String, CheckpointKind, usize, PathBuf)>,
    /// Stop once this many iterations are done (simulates a cancel or a crash).
    pub stop_after: Option<usize>,
    /// Iterations done, as last reported through `progress`.
    pub done: usize,
}

impl MemoryReporter {
    /// The series of one key, as (iteration, value).
    pub fn series(&self, key: &str) -> Vec<(usize, f64)> {
        self.points
            .iter()
            .filter(|p| p.key == key)
            .map(|p| (p.iteration, p.value))
            .collect()
    }
}

impl Reporter for MemoryReporter {
    fn metrics(&mut self, points: &[MetricPoint]) -> anyhow::Result<()> {
        self.points.extend_from_slice(points);
        Ok(())
    }

    fn checkpoint(
        &mut self,
        model: &str,
        kind: CheckpointKind,
        iteration: usize,
        file: &Path,
    ) -> anyhow::Result<()> {
        self.checkpoints
            .push((model.to_string(), kind, iteration, file.to_path_buf()));
        Ok(())
    }

    fn progress(&mut self, done: usize, _total: usize) {
        self.done = done;
    }

    fn should_stop(&mut self) -> bool {
        self.stop_after.is_some_and(|n| self.done >= n)
    }
}
