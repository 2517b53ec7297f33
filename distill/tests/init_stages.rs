//! Stages whose new model starts from given weights (issue 18, `models.X.init`): S1 that trains
//! nothing hands on the weights it was given, validated; an S2 student starts where its file is.

#[path = "common/stages.rs"]
mod stages;
#[path = "common/synth.rs"]
mod synth;

use std::path::Path;

use candle::Device;
use icod_distill::env::Dataset;
use icod_distill::kd::KdConfig;
use icod_distill::model::Agent;
use icod_distill::train::checkpoint::{load_model, read_tensors, save_model};
use icod_distill::train::init_weights::WeightsFile;
use icod_distill::train::s1::StageSettings;
use icod_distill::train::stage::{DistillInputs, Mode, StudentInit};
use icod_distill::train::{run_stage, MemoryReporter, StageInputs};

fn settings(iterations: usize) -> StageSettings {
    stages::small_settings(iterations)
}

/// A tiny-s model of `seed`, saved as `dir/name` with the dataset's vocabulary.
fn weights(ds: &Dataset, dir: &Path, name: &str, seed: u64) -> std::path::PathBuf {
    let cfg = synth::preset_for(ds, "tiny-s");
    let (_, varmap) = Agent::build(&cfg, seed, &Device::Cpu).unwrap();
    let path = dir.join(name);
    save_model(&path, &varmap, &cfg, Some(&ds.vocab().to_json())).unwrap();
    path
}

/// The model tensors of a checkpoint, sorted by name, as raw values.
fn model_tensors(path: &Path) -> Vec<(String, Vec<f32>)> {
    let (tensors, _) = read_tensors(path).unwrap();
    let mut v: Vec<(String, Vec<f32>)> = tensors
        .into_iter()
        .filter(|(k, _)| !k.starts_with("aux."))
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1().unwrap()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn s1_of_zero_iterations_validates_the_given_weights_and_hands_them_on() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = synth::small_dataset(&tmp.path().join("data"), 4, 2, 6);
    let given = weights(&ds, tmp.path(), "teacher.safetensors", 11);
    let inputs = StageInputs::S1 {
        name: "L".into(),
        config: synth::preset_for(&ds, "tiny-s"),
        init: Some(WeightsFile {
            path: given.clone(),
            strict: true,
            renames: Vec::new(),
        }),
    };
    let mut rep = MemoryReporter::default();
    let out = run_stage(
        &inputs,
        &settings(0),
        &ds,
        &tmp.path().join("s1"),
        false,
        &mut rep,
    )
    .unwrap();
    let model = &out.models[0];
    assert_eq!(
        model.best_step,
        Some(0),
        "the given weights are the best there is"
    );
    assert_eq!(model_tensors(&model.output), model_tensors(&given));
    // The report shows what the model starts from: the load's counts and its validation.
    let set = rep.series("init/variables_set");
    let expected = read_tensors(&given).unwrap().0.len() as f64;
    assert_eq!(set, [(0, expected)]);
    assert_eq!(rep.series("init/variables_missing"), [(0, 0.0)]);
    assert_eq!(rep.series("init/tensors_unused"), [(0, 0.0)]);
    let sr = rep.series("val_unseen/sr");
    assert_eq!(sr.len(), 1, "{sr:?}");
    assert_eq!(sr[0].0, 0);
    assert_eq!(
        model.before, model.after,
        "what is handed on is what was validated"
    );

    // The same file validated as a loaded checkpoint scores the same: the weights were taken
    // whole, not re-drawn from the stage's seed.
    let loaded = load_model(&given).unwrap();
    let again =
        icod_distill::train::validation::validate_splits(&loaded.agent, &ds, 64, 8).unwrap();
    assert_eq!(again, model.before);
}

#[test]
fn an_s2_student_with_weights_starts_from_them_not_from_its_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = synth::small_dataset(&tmp.path().join("data"), 4, 2, 6);
    let teacher = weights(&ds, tmp.path(), "teacher.safetensors", 1);
    let student = weights(&ds, tmp.path(), "student.safetensors", 2);
    let student_cfg = synth::preset_for(&ds, "tiny-s");
    let run = |init: StudentInit, dir: &str| {
        let inputs = DistillInputs {
            mode: Mode::Distill,
            teacher_name: "L".into(),
            teacher: teacher.clone(),
            student_name: "S".into(),
            student: init,
        };
        let mut rep = MemoryReporter::default();
        let out = stages::distill(
            &inputs,
            &settings(2),
            &KdConfig::default(),
            &ds,
            &tmp.path().join(dir),
            false,
            &mut rep,
        )
        .unwrap();
        (out, rep)
    };
    let (given, rep) = run(
        StudentInit::Initialised(
            student_cfg.clone(),
            WeightsFile {
                path: student.clone(),
                strict: true,
                renames: Vec::new(),
            },
        ),
        "given",
    );
    let (seeded, _) = run(StudentInit::Scratch(student_cfg), "seeded");
    let loaded = load_model(&student).unwrap();
    let expected =
        icod_distill::train::validation::validate_splits(&loaded.agent, &ds, 64, 8).unwrap();
    assert_eq!(
        given.models[1].before, expected,
        "validated as the file scores"
    );
    assert_ne!(
        model_tensors(given.models[1].last.as_ref().unwrap()),
        model_tensors(seeded.models[1].last.as_ref().unwrap()),
        "another start, another student"
    );
    assert!(!rep.series("S/init/variables_set").is_empty());
    assert!(given.models[1].trained);
}
