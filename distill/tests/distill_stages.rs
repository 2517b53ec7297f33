//! S2/S3/S4 mechanics on a small synthetic dataset: gradient flow through the distillation
//! rollouts, and the runner's checkpoints, metrics and before/after validation.

#[path = "common/stages.rs"]
mod stages;
#[path = "common/synth.rs"]
mod synth;

use std::collections::BTreeSet;
use std::path::Path;

use candle::{DType, Device, Tensor};
use candle_nn::VarMap;
use icod_distill::env::{Dataset, Episode};
use icod_distill::kd::{
    combine, mkrw_weights, KdConfig, KdProjections, MkrwDraw, ProjectionSide, S3Projections,
    TeacherFeatures, Weighting,
};
use icod_distill::model::{Agent, AgentConfig};
use icod_distill::train::checkpoint::{read_tensors, save_model};
use icod_distill::train::kd_loss::KdAccumulator;
use icod_distill::train::rollout::{rollout, Policy, RolloutOptions};
use icod_distill::train::s1::StageSettings;
use icod_distill::train::stage::{DistillInputs, Mode, StudentInit};
use icod_distill::train::{MemoryReporter, StageInputs};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn small_dataset(dir: &Path) -> Dataset {
    synth::small_dataset(dir, 4, 2, 6)
}

fn config(ds: &Dataset, preset: &str) -> AgentConfig {
    synth::preset_for(ds, preset)
}

fn settings(iterations: usize) -> StageSettings {
    stages::small_settings(iterations)
}

fn vars_of(varmap: &VarMap) -> Vec<(String, Tensor)> {
    let data = varmap.data().lock().unwrap();
    let mut v: Vec<(String, Tensor)> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn grad_abs_sum(grads: &candle::backprop::GradStore, t: &Tensor) -> Option<f32> {
    icod_distill::kd::grad_abs_sum(grads, t).unwrap()
}

/// The variables of `varmap` whose gradient is missing or zero.
fn without_gradient(grads: &candle::backprop::GradStore, varmap: &VarMap) -> Vec<String> {
    vars_of(varmap)
        .into_iter()
        .filter(|(_, t)| !grad_abs_sum(grads, t).is_some_and(|g| g > 0.0 && g.is_finite()))
        .map(|(n, _)| n)
        .collect()
}

/// One teacher-forcing distillation rollout of `batch`: each learner (by index into
/// `[teacher, student]`) accumulates its MAKD + CE loss against the other; returns the sum of
/// the learners' combined losses.
fn distillation_loss(
    agents: [&Agent; 2],
    learners: &[(usize, &KdProjections)],
    frozen_teacher: bool,
    ds: &Dataset,
    batch: &[&Episode],
    kd: &KdConfig,
) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let opts = RolloutOptions {
        policy: Policy::Expert,
        max_action_len: 15,
        train: true,
        frozen_followers: frozen_teacher,
        no_instructions: false,
    };
    let mut accs: Vec<KdAccumulator> = learners
        .iter()
        .map(|(_, p)| KdAccumulator::new(kd, p, None, Default::default()))
        .collect();
    rollout(&agents, 1, ds, batch, opts, &mut rng, |r| {
        for (acc, (k, _)) in accs.iter_mut().zip(learners) {
            acc.add_step(r.t, &r.outputs[*k], &r.outputs[1 - *k], r.targets)?;
        }
        Ok(())
    })
    .unwrap();
    let mut total: Option<Tensor> = None;
    for acc in accs {
        let r = acc.finish().unwrap().unwrap();
        assert_eq!(r.abilities.len(), 5, "all five abilities contribute");
        let lambda = Tensor::new(
            mkrw_weights(5, kd.mkrw_k, kd.mkrw_temperature, &mut rng).as_slice(),
            &Device::Cpu,
        )
        .unwrap();
        let per: Vec<_> = r
            .abilities
            .iter()
            .map(|(a, t)| (*a, t.reshape(1).unwrap()))
            .collect();
        let ones = Tensor::ones(1, DType::F32, &Device::Cpu).unwrap();
        let c = combine(&per, &lambda, &ones, &r.ce, kd.alpha).unwrap();
        assert!(c.kd > 0.0 && c.ce > 0.0, "kd {} ce {}", c.kd, c.ce);
        total = Some(match total {
            Some(t) => (t + c.total).unwrap(),
            None => c.total,
        });
    }
    total.unwrap()
}

fn projections(aux: &VarMap, kd: &KdConfig, own: usize, partner: usize) -> KdProjections {
    KdProjections::seeded(aux, &kd.enabled_abilities(), own, partner, 9, &Device::Cpu).unwrap()
}

#[test]
fn s2_reaches_every_student_variable_and_no_teacher_variable() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let dev = Device::Cpu;
    let (teacher, teacher_vars) = Agent::build(&config(&ds, "tiny-l"), 1, &dev).unwrap();
    let (student, student_vars) = Agent::build(&config(&ds, "tiny-s"), 2, &dev).unwrap();
    let kd = KdConfig::default();
    let aux = VarMap::new();
    let proj = projections(&aux, &kd, 16, 64);
    let train = ds.split("train").unwrap();
    let batch: Vec<&Episode> = train.iter().take(6).collect();
    let loss = distillation_loss([&teacher, &student], &[(1, &proj)], true, &ds, &batch, &kd);
    let grads = loss.backward().unwrap();
    assert_eq!(
        without_gradient(&grads, &student_vars),
        Vec::<String>::new()
    );
    assert_eq!(without_gradient(&grads, &aux), Vec::<String>::new());
    let reached: Vec<String> = vars_of(&teacher_vars)
        .into_iter()
        .filter(|(_, t)| grad_abs_sum(&grads, t).is_some_and(|g| g != 0.0))
        .map(|(n, _)| n)
        .collect();
    assert_eq!(
        reached,
        Vec::<String>::new(),
        "teacher variables with gradient"
    );
}

#[test]
fn s3_reaches_every_variable_of_both_models() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let dev = Device::Cpu;
    let (teacher, teacher_vars) = Agent::build(&config(&ds, "tiny-b"), 1, &dev).unwrap();
    let (student, student_vars) = Agent::build(&config(&ds, "tiny-s"), 2, &dev).unwrap();
    let kd = KdConfig::default();
    let (aux_t, aux_s) = (VarMap::new(), VarMap::new());
    let proj_t = projections(&aux_t, &kd, 48, 16);
    let proj_s = projections(&aux_s, &kd, 16, 48);
    let train = ds.split("train").unwrap();
    let batch: Vec<&Episode> = train.iter().take(6).collect();
    // The teacher with a projection of its own (`own-projection`), then against the
    // student's (the default): every variable of both models and of the projections learns.
    for teacher_proj in [proj_t, proj_s.for_partner()] {
        let loss = distillation_loss(
            [&teacher, &student],
            &[(0, &teacher_proj), (1, &proj_s)],
            false,
            &ds,
            &batch,
            &kd,
        );
        let grads = loss.backward().unwrap();
        let mut groups = vec![
            ("teacher", &teacher_vars),
            ("student", &student_vars),
            ("student projections", &aux_s),
        ];
        if teacher_proj.side() == ProjectionSide::Learner {
            groups.push(("teacher projections", &aux_t));
        }
        for (name, vars) in groups {
            assert_eq!(
                without_gradient(&grads, vars),
                Vec::<String>::new(),
                "{name}"
            );
        }
    }
}

fn write_teacher(ds: &Dataset, dir: &Path, preset: &str, seed: u64) -> std::path::PathBuf {
    let cfg = config(ds, preset);
    let (_, varmap) = Agent::build(&cfg, seed, &Device::Cpu).unwrap();
    let path = dir.join(format!("{preset}.safetensors"));
    save_model(&path, &varmap, &cfg, Some(&ds.vocab().to_json())).unwrap();
    path
}

fn tensor_names(path: &Path) -> BTreeSet<String> {
    read_tensors(path).unwrap().0.into_keys().collect()
}

#[test]
fn s2_trains_the_student_and_s3_continues_its_projections() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let teacher = write_teacher(&ds, tmp.path(), "tiny-b", 1);
    let teacher_bytes = std::fs::read(&teacher).unwrap();
    let student_cfg = config(&ds, "tiny-s");
    let inputs = DistillInputs {
        mode: Mode::Distill,
        teacher_name: "B".into(),
        teacher: teacher.clone(),
        student_name: "S".into(),
        student: StudentInit::Scratch(student_cfg.clone()),
    };
    let mut rep = MemoryReporter::default();
    let out = stages::distill(
        &inputs,
        &settings(3),
        &KdConfig::default(),
        &ds,
        &tmp.path().join("s2"),
        false,
        &mut rep,
    )
    .unwrap();
    assert_eq!(std::fs::read(&teacher).unwrap(), teacher_bytes);
    let [t, s] = &out.models[..] else {
        panic!("two models: {:?}", out.models)
    };
    assert!(!t.trained && t.output == teacher && t.before == t.after);
    assert!(s.trained && s.last.is_some());
    // Validated before (iteration 0) and at 2 and 3.
    let seen: Vec<usize> = rep.series("S/val_unseen/sr").iter().map(|p| p.0).collect();
    assert_eq!(seen, [0, 2, 3]);
    assert_eq!(
        rep.series("B/val_unseen/sr").len(),
        1,
        "the frozen teacher once"
    );
    // MKRW's λ sum to K = 5 every iteration; γ is a probability-like weight.
    for it in 1..=3 {
        let lambda: f64 = rep
            .points
            .iter()
            .filter(|p| p.iteration == it && p.key.starts_with("S/lambda/"))
            .map(|p| p.value)
            .sum();
        assert!((lambda - 5.0).abs() < 1e-4, "iteration {it}: Σλ = {lambda}");
    }
    assert!(rep
        .series("S/gamma")
        .iter()
        .all(|p| p.1 > 0.0 && p.1 <= 1.0));
    // The exported student has a fresh student's variables and, beside them, the KD
    // projections it learned with (for S3), but no other training-only variable.
    let (_, fresh) = Agent::build(&student_cfg, 0, &Device::Cpu).unwrap();
    let mut want: BTreeSet<String> = vars_of(&fresh).into_iter().map(|(n, _)| n).collect();
    for ability in ["text", "visual", "local", "global"] {
        for part in ["weight", "bias"] {
            want.insert(format!("aux.kd_proj.{ability}.{part}"));
        }
    }
    for file in [&s.output, s.last.as_ref().unwrap()] {
        assert_eq!(tensor_names(file), want, "{}", file.display());
    }

    // S3 continues them (the public code): after one step at lr 1e-4 they are within 1e-3 of
    // S2's, where new ones (`s3_projections = "fresh"`, another seed) are N(0, 0.02²) draws.
    // S3's teacher learns against the student's projection and so saves none of its own,
    // unless it is to learn its own (`s3_teacher_features = "own-projection"`), B → S.
    let s3 = |kd: KdConfig, dir: &str| {
        let inputs = DistillInputs {
            mode: Mode::CoTrain,
            teacher_name: "B".into(),
            teacher: teacher.clone(),
            student_name: "S".into(),
            student: StudentInit::Checkpoint(s.output.clone()),
        };
        let settings = StageSettings {
            lr: 1e-4,
            seed: 6,
            ..settings(1)
        };
        let out = stages::distill(
            &inputs,
            &settings,
            &kd,
            &ds,
            &tmp.path().join(dir),
            false,
            &mut MemoryReporter::default(),
        )
        .unwrap();
        let last = |i: usize| {
            read_tensors(out.models[i].last.as_ref().unwrap())
                .unwrap()
                .0
        };
        (last(0), last(1))
    };
    let s2_tensors = read_tensors(&s.output).unwrap().0;
    let largest_change = |after: &std::collections::HashMap<String, Tensor>| {
        let key = "aux.kd_proj.local.weight";
        let d = (&after[key] - &s2_tensors[key]).unwrap().abs().unwrap();
        d.flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let (teacher_now, student_now) = s3(KdConfig::default(), "s3");
    let carried = largest_change(&student_now);
    assert!(carried < 1e-3, "carried projections moved by {carried}");
    assert!(!teacher_now.keys().any(|k| k.starts_with("aux.")));
    let old = KdConfig {
        s3_projections: S3Projections::Fresh,
        s3_teacher_features: TeacherFeatures::OwnProjection,
        ..KdConfig::default()
    };
    let (teacher_old, student_old) = s3(old, "s3-old");
    let fresh = largest_change(&student_old);
    assert!(fresh > 0.02, "fresh projections are within {fresh} of S2's");
    assert_eq!(
        teacher_old["aux.kd_proj.local.weight"].dims(),
        [student_cfg.hidden, config(&ds, "tiny-b").hidden]
    );
}

#[test]
fn s3_changes_both_models_and_keeps_the_better_of_before_and_after() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let teacher = write_teacher(&ds, tmp.path(), "tiny-b", 1);
    let student = write_teacher(&ds, tmp.path(), "tiny-s", 2);
    let inputs = DistillInputs {
        mode: Mode::CoTrain,
        teacher_name: "B".into(),
        teacher: teacher.clone(),
        student_name: "S".into(),
        student: StudentInit::Checkpoint(student.clone()),
    };
    let mut rep = MemoryReporter::default();
    let out = stages::distill(
        &inputs,
        &settings(2),
        &KdConfig {
            beta: 0.0,
            ..KdConfig::default()
        },
        &ds,
        &tmp.path().join("s3"),
        false,
        &mut rep,
    )
    .unwrap();
    assert_eq!(out.models.len(), 2);
    for (m, input) in out.models.iter().zip([&teacher, &student]) {
        assert!(m.trained, "{}", m.name);
        let before = read_tensors(input).unwrap().0;
        let after = read_tensors(m.last.as_ref().unwrap()).unwrap().0;
        let changed = before.iter().any(|(k, t)| {
            let d = (t - &after[k]).unwrap().abs().unwrap().sum_all().unwrap();
            d.to_scalar::<f32>().unwrap() > 0.0
        });
        assert!(changed, "{}: co-training changed no weight", m.name);
        // Best = whichever of before and after scores higher on val_unseen.
        let score = |e: &[(String, icod_distill::eval::Summary)]| {
            let s = &e.iter().find(|(s, _)| s == "val_unseen").unwrap().1;
            s.sr + s.spl
        };
        assert!(score(&m.after) >= score(&m.before), "{}", m.name);
        assert!(rep.series(&format!("{}/loss", m.name)).len() == 2);
    }
    // MKRW per decision (the default): teacher and student weigh every decision alike.
    let student_lambda = rep.series("S/lambda/local");
    assert_eq!(student_lambda.len(), 2);
    assert_eq!(
        rep.series("B/lambda/local"),
        student_lambda,
        "one λ for both models"
    );
    // β = 0 turns MKTD off: γ is exactly 1.
    assert!(rep.series("S/gamma").iter().all(|p| p.1 == 1.0));
    assert!(rep.series("B/gamma").iter().all(|p| p.1 == 1.0));
}

#[test]
fn weightings_and_ability_switches_reach_the_reported_lambda() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let teacher = write_teacher(&ds, tmp.path(), "tiny-b", 1);
    let run = |kd: KdConfig, dir: &str| {
        let inputs = DistillInputs {
            mode: Mode::Distill,
            teacher_name: "B".into(),
            teacher: teacher.clone(),
            student_name: "S".into(),
            student: StudentInit::Scratch(config(&ds, "tiny-s")),
        };
        let mut rep = MemoryReporter::default();
        stages::distill(
            &inputs,
            &StageSettings {
                eval_every: 100,
                ..settings(2)
            },
            &kd,
            &ds,
            &tmp.path().join(dir),
            false,
            &mut rep,
        )
        .unwrap();
        rep
    };
    let lambdas = |rep: &MemoryReporter, it: usize| -> Vec<(String, f64)> {
        rep.points
            .iter()
            .filter(|p| p.iteration == it && p.key.starts_with("S/lambda/"))
            .map(|p| (p.key.clone(), p.value))
            .collect()
    };
    let equal = run(
        KdConfig {
            weighting: Weighting::Equal,
            ..KdConfig::default()
        },
        "equal",
    );
    assert!(lambdas(&equal, 1).iter().all(|(_, v)| *v == 1.0));
    let learned = run(
        KdConfig {
            weighting: Weighting::Learned,
            ..KdConfig::default()
        },
        "learned",
    );
    // θ starts at 0: λ = K/M = 1 each; after a step they move but still sum to K.
    assert!(lambdas(&learned, 1)
        .iter()
        .all(|(_, v)| (v - 1.0).abs() < 1e-6));
    let sum2: f64 = lambdas(&learned, 2).iter().map(|(_, v)| v).sum();
    assert!((sum2 - 5.0).abs() < 1e-4, "{sum2}");
    assert!(lambdas(&learned, 2)
        .iter()
        .any(|(_, v)| (v - 1.0).abs() > 1e-7));
    let adjusted = run(
        KdConfig {
            weighting: Weighting::GradAdjust,
            ..KdConfig::default()
        },
        "grad-adjust",
    );
    let sum: f64 = lambdas(&adjusted, 1).iter().map(|(_, v)| v).sum();
    assert!((sum - 5.0).abs() < 1e-3, "grad-adjust λ sum to M: {sum}");
    // Only the decision ability: one λ, and one KD component.
    let mut only = KdConfig::default();
    only.abilities.text = false;
    only.abilities.visual = false;
    only.abilities.local = false;
    only.abilities.global = false;
    let rep = run(only.clone(), "decision-only");
    let reported = lambdas(&rep, 1);
    let names: Vec<&str> = reported.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(names, ["S/lambda/decision"]);
    // Drawn over all five abilities at every decision (the public code): the decision's share
    // of K, not all of it. Drawn per iteration over the enabled ones: all of K.
    assert!(reported[0].1 > 0.0 && reported[0].1 < 4.0, "{reported:?}");
    let per_iteration = run(
        KdConfig {
            mkrw_draw: MkrwDraw::PerIteration,
            ..only
        },
        "decision-only-per-iteration",
    );
    assert!((lambdas(&per_iteration, 1)[0].1 - 5.0).abs() < 1e-5);
}

#[test]
fn a_stopped_s3_resumes_to_the_uninterrupted_runs_losses() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let teacher = write_teacher(&ds, tmp.path(), "tiny-b", 1);
    let student = write_teacher(&ds, tmp.path(), "tiny-s", 2);
    let inputs = DistillInputs {
        mode: Mode::CoTrain,
        teacher_name: "B".into(),
        teacher,
        student_name: "S".into(),
        student: StudentInit::Checkpoint(student),
    };
    // Learned weights: their θ lives outside the models and must be restored too.
    let kd = KdConfig {
        weighting: Weighting::Learned,
        ..KdConfig::default()
    };
    let s = StageSettings {
        resume_every: 0,
        ..settings(4)
    };
    let mut full = MemoryReporter::default();
    stages::distill(
        &inputs,
        &s,
        &kd,
        &ds,
        &tmp.path().join("a"),
        false,
        &mut full,
    )
    .unwrap();
    let dir = tmp.path().join("b");
    let mut first = MemoryReporter {
        stop_after: Some(2),
        ..Default::default()
    };
    let err = stages::distill(&inputs, &s, &kd, &ds, &dir, false, &mut first).unwrap_err();
    assert!(err.to_string().contains("stopped at iteration 2"), "{err}");
    assert!(StageInputs::Distill(inputs.clone(), kd.clone()).can_resume(&dir));
    let mut second = MemoryReporter::default();
    let out = stages::distill(&inputs, &s, &kd, &ds, &dir, true, &mut second).unwrap();
    for key in ["B/loss", "S/loss", "S/lambda/text", "S/val_unseen/sr"] {
        let a = full.series(key);
        let b: Vec<(usize, f64)> = first
            .series(key)
            .into_iter()
            .chain(second.series(key))
            .collect();
        assert_eq!(a.len(), b.len(), "{key}: {a:?} vs {b:?}");
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.0, y.0, "{key}");
            assert!((x.1 - y.1).abs() < 1e-4, "{key} diverged: {a:?} vs {b:?}");
        }
    }
    assert_eq!(out.models.len(), 2);
}

#[test]
fn an_s2_student_from_scratch_grounds_first_and_s3_refuses_grounding() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let teacher = write_teacher(&ds, tmp.path(), "tiny-b", 1);
    let inputs = DistillInputs {
        mode: Mode::Distill,
        teacher_name: "B".into(),
        teacher: teacher.clone(),
        student_name: "S".into(),
        student: StudentInit::Scratch(config(&ds, "tiny-s")),
    };
    let with_grounding = StageSettings {
        grounding_iterations: 2,
        grounding_batch_size: 6,
        ..settings(4)
    };
    let mut rep = MemoryReporter::default();
    stages::distill(
        &inputs,
        &with_grounding,
        &KdConfig::default(),
        &ds,
        &tmp.path().join("s2"),
        false,
        &mut rep,
    )
    .unwrap();
    let iterations = |key: &str| rep.series(key).iter().map(|p| p.0).collect::<Vec<_>>();
    assert_eq!(iterations("S/loss/grounding"), [1, 2]);
    assert!(rep.series("S/loss/grounding").iter().all(|p| p.1 > 0.0));
    assert_eq!(iterations("S/kd"), [3, 4], "distillation after grounding");
    assert_eq!(
        iterations("S/lr"),
        [1, 2, 3, 4],
        "one optimizer over both phases"
    );
    assert_eq!(
        iterations("S/val_unseen/sr"),
        [0, 4],
        "before, then after grounding"
    );

    let co_train = DistillInputs {
        mode: Mode::CoTrain,
        student: StudentInit::Checkpoint(write_teacher(&ds, tmp.path(), "tiny-s", 2)),
        ..inputs
    };
    let err = stages::distill(
        &co_train,
        &with_grounding,
        &KdConfig::default(),
        &ds,
        &tmp.path().join("s3"),
        false,
        &mut MemoryReporter::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("grounding_iterations"), "{err}");
}

/// Without dropout, equal weights and teacher forcing alone, a distillation iteration draws no
/// randomness, so two shards must compute the very losses and update of the whole batch (the
/// second iteration's losses show the first step was the same), for S2 and for S3; with
/// dropout the shards' own RNG streams make another, but reproducible, run.
#[test]
fn kd_shards_compute_the_same_losses_and_step_as_one_batch() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let no_dropout = |preset: &str| AgentConfig {
        dropout: 0.0,
        attn_dropout: 0.0,
        ..config(&ds, preset)
    };
    let teacher_cfg = no_dropout("tiny-b");
    let (_, varmap) = Agent::build(&teacher_cfg, 1, &Device::Cpu).unwrap();
    let teacher = tmp.path().join("teacher.safetensors");
    save_model(&teacher, &varmap, &teacher_cfg, Some(&ds.vocab().to_json())).unwrap();
    let student_cfg = no_dropout("tiny-s");
    let (_, varmap) = Agent::build(&student_cfg, 2, &Device::Cpu).unwrap();
    let student = tmp.path().join("student.safetensors");
    save_model(&student, &varmap, &student_cfg, Some(&ds.vocab().to_json())).unwrap();
    let kd = KdConfig {
        weighting: Weighting::Equal,
        ..KdConfig::default()
    };
    for (mode, init) in [
        (Mode::Distill, StudentInit::Scratch(student_cfg.clone())),
        (Mode::CoTrain, StudentInit::Checkpoint(student.clone())),
    ] {
        let inputs = DistillInputs {
            mode,
            teacher_name: "B".into(),
            teacher: teacher.clone(),
            student_name: "S".into(),
            student: init,
        };
        let run = |shards: usize, dir: &str| {
            let s = StageSettings {
                shards,
                teacher_forcing_only: 3,
                eval_every: 3,
                resume_every: 0,
                ..settings(2)
            };
            let mut rep = MemoryReporter::default();
            stages::distill(
                &inputs,
                &s,
                &kd,
                &ds,
                &tmp.path().join(dir),
                false,
                &mut rep,
            )
            .unwrap();
            rep
        };
        let one = run(1, &format!("{mode:?}-one"));
        let two = run(2, &format!("{mode:?}-two"));
        let mut keys = vec!["loss", "S/loss", "S/ce", "S/kd", "S/kd/local", "S/gamma"];
        if mode == Mode::CoTrain {
            keys.extend(["B/loss", "B/kd/decision"]);
        }
        for key in keys {
            let (a, b) = (one.series(key), two.series(key));
            assert_eq!(a.len(), 2, "{mode:?} {key}: {a:?}");
            assert_eq!(a.len(), b.len(), "{mode:?} {key}");
            for ((i, x), (j, y)) in a.iter().zip(&b) {
                assert_eq!(i, j);
                assert!(
                    (x - y).abs() < 1e-5 * x.abs().max(1.0),
                    "{mode:?} {key}: {a:?} vs {b:?}"
                );
            }
        }
    }
    // With dropout: another run for two shards, the same one each time.
    let inputs = DistillInputs {
        mode: Mode::Distill,
        teacher_name: "B".into(),
        teacher: write_teacher(&ds, tmp.path(), "tiny-b", 1),
        student_name: "S".into(),
        student: StudentInit::Scratch(config(&ds, "tiny-s")),
    };
    let with_dropout = |dir: &str| {
        let s = StageSettings {
            shards: 2,
            ..settings(2)
        };
        let mut rep = MemoryReporter::default();
        stages::distill(
            &inputs,
            &s,
            &KdConfig::default(),
            &ds,
            &tmp.path().join(dir),
            false,
            &mut rep,
        )
        .unwrap();
        rep.series("S/loss")
    };
    assert_eq!(with_dropout("d1"), with_dropout("d2"));
}
