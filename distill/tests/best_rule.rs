//! One rule picks the best checkpoint in every stage (issue 16): SR + SPL on val_unseen, and on
//! val_seen when the dataset has none. S1 used to look at val_unseen only, so without it S1
//! handed on no best checkpoint while S2 picked one by val_seen.

#[path = "common/stages.rs"]
mod stages;
#[path = "common/synth.rs"]
mod synth;

use std::path::Path;

use icod_distill::env::Dataset;
use icod_distill::kd::KdConfig;
use icod_distill::train::s1::{S1Settings, StageSettings};
use icod_distill::train::stage::{DistillInputs, Mode, StudentInit};
use icod_distill::train::{CheckpointKind, MemoryReporter};

/// A small synthetic dataset whose val_unseen annotations were never written.
fn dataset_without_val_unseen(dir: &Path) -> Dataset {
    synth::small_dataset(dir, 3, 2, 6);
    std::fs::remove_file(dir.join("R2R_val_unseen.json")).unwrap();
    let ds = Dataset::load(dir).unwrap();
    assert!(ds.split("val_unseen").is_err() && ds.split("val_seen").is_ok());
    ds
}

/// The iteration a best rule of "SR + SPL, the first of equals" picks from reported points.
fn best_by(rep: &MemoryReporter, prefix: &str) -> usize {
    let sr = rep.series(&format!("{prefix}/sr"));
    let spl = rep.series(&format!("{prefix}/spl"));
    assert!(!sr.is_empty(), "no {prefix} validation was reported");
    let mut best: Option<(usize, f64)> = None;
    for ((it, a), (it2, b)) in sr.iter().zip(&spl) {
        assert_eq!(it, it2);
        if best.is_none_or(|(_, s)| a + b > s) {
            best = Some((*it, a + b));
        }
    }
    best.unwrap().0
}

#[test]
fn s1_and_s2_pick_their_best_by_val_seen_when_there_is_no_val_unseen() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset_without_val_unseen(&tmp.path().join("data"));
    let cfg = synth::preset_for(&ds, "tiny-s");

    let s1 = S1Settings {
        iterations: 4,
        batch_size: 4,
        eval_every: 2,
        eval_episodes: 8,
        seed: 11,
        ..S1Settings::default()
    };
    let mut rep = MemoryReporter::default();
    let out = stages::s1("L", &cfg, &s1, &ds, &tmp.path().join("s1"), false, &mut rep).unwrap();
    assert!(rep.series("val_unseen/sr").is_empty());
    assert_eq!(out.best_step, Some(best_by(&rep, "val_seen")));
    assert!(out.output.ends_with("L.best.safetensors") && out.output.is_file());
    assert!(rep.checkpoints.iter().any(|c| c.1 == CheckpointKind::Best));
    let splits: Vec<&str> = out.after.iter().map(|(s, _)| s.as_str()).collect();
    assert_eq!(splits, ["val_seen"]);

    let inputs = DistillInputs {
        mode: Mode::Distill,
        teacher_name: "L".into(),
        teacher: out.last.clone().unwrap(),
        student_name: "S".into(),
        student: StudentInit::Scratch(cfg.clone()),
    };
    let s2 = StageSettings {
        iterations: 4,
        batch_size: 4,
        eval_every: 2,
        eval_episodes: 8,
        teacher_forcing_only: 1,
        seed: 5,
        ..StageSettings::default()
    };
    let mut rep = MemoryReporter::default();
    let out = stages::distill(
        &inputs,
        &s2,
        &KdConfig::default(),
        &ds,
        &tmp.path().join("s2"),
        false,
        &mut rep,
    )
    .unwrap();
    let student = out.models.iter().find(|m| m.name == "S").unwrap();
    assert!(rep.series("S/val_unseen/sr").is_empty());
    assert_eq!(student.best_step, Some(best_by(&rep, "S/val_seen")));
}
