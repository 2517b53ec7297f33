//! Validation elsewhere (issue 19): a reporter that `validates_elsewhere` gets each model the
//! trainer would have validated as a candidate file, at the same iterations, and the trainer
//! validates nothing itself; what it trains is the same as when it validates in place.

#[path = "common/stages.rs"]
mod stages;
#[path = "common/synth.rs"]
mod synth;

use std::path::{Path, PathBuf};

use icod_distill::env::Dataset;
use icod_distill::kd::KdConfig;
use icod_distill::train::checkpoint::read_tensors;
use icod_distill::train::stage::{DistillInputs, Mode, StudentInit};
use icod_distill::train::{CheckpointKind, MemoryReporter, MetricPoint, Reporter};

/// Keeps what it is sent, and takes candidates: (model, iteration, splits, a copy of the file).
#[derive(Default)]
struct Elsewhere {
    memory: MemoryReporter,
    candidates: Vec<(String, usize, Vec<String>, PathBuf)>,
}

/// Whether two checkpoints hold the same tensors, value for value.
fn same_weights(a: &Path, b: &Path) -> bool {
    let (a, _) = read_tensors(a).unwrap();
    let (b, _) = read_tensors(b).unwrap();
    let values = |t: &candle::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    a.len() == b.len()
        && a.iter()
            .all(|(name, t)| b.get(name).is_some_and(|u| values(t) == values(u)))
}

impl Reporter for Elsewhere {
    fn metrics(&mut self, points: &[MetricPoint]) -> anyhow::Result<()> {
        self.memory.metrics(points)
    }
    fn checkpoint(
        &mut self,
        model: &str,
        kind: CheckpointKind,
        iteration: usize,
        file: &Path,
    ) -> anyhow::Result<()> {
        self.memory.checkpoint(model, kind, iteration, file)
    }
    fn validates_elsewhere(&self) -> bool {
        true
    }
    fn candidate(
        &mut self,
        model: &str,
        iteration: usize,
        file: &Path,
        splits: &[String],
    ) -> anyhow::Result<()> {
        let copy = file.with_file_name(format!("{model}.candidate-{iteration}.safetensors"));
        std::fs::copy(file, &copy)?;
        self.candidates
            .push((model.to_string(), iteration, splits.to_vec(), copy));
        Ok(())
    }
}

fn validation_keys(rep: &MemoryReporter) -> Vec<&str> {
    rep.points
        .iter()
        .map(|p| p.key.as_str())
        .filter(|k| k.contains("val_seen/") || k.contains("val_unseen/"))
        .collect()
}

fn small_dataset(dir: &Path) -> Dataset {
    synth::small_dataset(dir, 3, 2, 6)
}

#[test]
fn s1_sends_candidates_where_it_would_validate_and_trains_the_same() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = synth::preset_for(&ds, "tiny-s");
    let settings = stages::small_settings(5);

    let mut here = MemoryReporter::default();
    let local = stages::s1(
        "L",
        &cfg,
        &settings,
        &ds,
        &tmp.path().join("here"),
        false,
        &mut here,
    )
    .unwrap();
    let mut away = Elsewhere::default();
    let deferred = stages::s1(
        "L",
        &cfg,
        &settings,
        &ds,
        &tmp.path().join("away"),
        false,
        &mut away,
    )
    .unwrap();

    // In place: validations at 2, 4 and 5 (every 2, and the last iteration).
    let validated: Vec<usize> = here.series("val_unseen/sr").iter().map(|p| p.0).collect();
    assert_eq!(validated, [2, 4, 5]);
    // Elsewhere: a candidate at each of them (a new model enters untrained: none at 0), on the
    // splits the dataset has, and no validation by the trainer.
    let at: Vec<(&str, usize)> = away
        .candidates
        .iter()
        .map(|c| (c.0.as_str(), c.1))
        .collect();
    assert_eq!(at, [("L", 2), ("L", 4), ("L", 5)]);
    assert!(away
        .candidates
        .iter()
        .all(|c| c.2 == ["val_seen", "val_unseen"]));
    assert!(
        validation_keys(&away.memory).is_empty(),
        "the trainer validated nothing"
    );
    assert!(!away
        .memory
        .checkpoints
        .iter()
        .any(|c| c.1 == CheckpointKind::Best));
    assert_eq!(
        deferred.best_step, None,
        "the best is chosen where the scores go"
    );
    assert_eq!(deferred.output, deferred.last.clone().unwrap());

    // Validation draws no randomness: the same training either way, and the last candidate
    // is the last checkpoint.
    let (last_here, last_away) = (local.last.unwrap(), deferred.last.clone().unwrap());
    assert!(
        same_weights(&last_here, &last_away),
        "deferring validation changed what was trained"
    );
    assert!(same_weights(&away.candidates.last().unwrap().3, &last_away));
    assert!(
        !same_weights(&away.candidates[0].3, &last_away),
        "a candidate is its iteration's"
    );
    assert_eq!(here.series("loss").len(), 5);
    assert_eq!(
        here.series("loss"),
        away.memory.series("loss"),
        "the same losses"
    );
}

#[test]
fn s2_sends_its_student_as_it_entered_and_at_each_validation_point() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = synth::preset_for(&ds, "tiny-s");
    let mut rep = MemoryReporter::default();
    let s1 = stages::s1(
        "L",
        &cfg,
        &stages::small_settings(2),
        &ds,
        &tmp.path().join("s1"),
        false,
        &mut rep,
    )
    .unwrap();
    let inputs = DistillInputs {
        mode: Mode::Distill,
        teacher_name: "L".into(),
        teacher: s1.last.clone().unwrap(),
        student_name: "S".into(),
        student: StudentInit::Scratch(cfg.clone()),
    };
    let mut away = Elsewhere::default();
    let out = stages::distill(
        &inputs,
        &stages::small_settings(4),
        &KdConfig::default(),
        &ds,
        &tmp.path().join("s2"),
        false,
        &mut away,
    )
    .unwrap();
    // The frozen teacher as it entered (its scores are reported, as S2 always did), the
    // student at 0, 2 and 4.
    let at: Vec<(&str, usize)> = away
        .candidates
        .iter()
        .map(|c| (c.0.as_str(), c.1))
        .collect();
    assert_eq!(at, [("L", 0), ("S", 0), ("S", 2), ("S", 4)]);
    assert!(same_weights(
        &away.candidates[0].3,
        s1.last.as_ref().unwrap()
    ));
    assert!(validation_keys(&away.memory).is_empty());
    let student = out.models.iter().find(|m| m.name == "S").unwrap();
    assert_eq!(student.best_step, None);
    let teacher = out.models.iter().find(|m| m.name == "L").unwrap();
    assert_eq!((teacher.trained, teacher.best_step), (false, Some(0)));
}
