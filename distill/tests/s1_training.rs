//! S1 mechanics on a small synthetic dataset: a few iterations of real training.

#[path = "common/stages.rs"]
mod stages;
#[path = "common/synth.rs"]
mod synth;

use std::path::Path;

use icod_distill::env::Dataset;
use icod_distill::model::AgentConfig;
use icod_distill::train::checkpoint::load_model;
use icod_distill::train::s1::S1Settings;
use icod_distill::train::validation::evaluate_split;
use icod_distill::train::{CheckpointKind, MemoryReporter};

fn small_dataset(dir: &Path) -> Dataset {
    synth::small_dataset(dir, 3, 3, 8)
}

fn tiny(ds: &Dataset) -> AgentConfig {
    synth::preset_for(ds, "tiny-s")
}

fn settings(iterations: usize) -> S1Settings {
    S1Settings {
        iterations,
        batch_size: 4,
        eval_every: 2,
        eval_episodes: 12,
        resume_every: 2,
        seed: 11,
        ..S1Settings::default()
    }
}

#[test]
fn s1_trains_reports_and_checkpoints() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = tiny(&ds);
    let mut rep = MemoryReporter::default();
    let t0 = std::time::Instant::now();
    let out = stages::s1(
        "L",
        &cfg,
        &settings(4),
        &ds,
        &tmp.path().join("out"),
        false,
        &mut rep,
    )
    .unwrap();
    eprintln!("4 iterations in {:?}", t0.elapsed());
    let losses = rep.series("loss");
    assert_eq!(losses.iter().map(|p| p.0).collect::<Vec<_>>(), [1, 2, 3, 4]);
    assert!(
        losses.iter().all(|p| p.1.is_finite() && p.1 > 0.0),
        "{losses:?}"
    );
    assert_eq!(rep.series("val_unseen/sr").len(), 2, "validated at 2 and 4");
    let kinds: Vec<CheckpointKind> = rep.checkpoints.iter().map(|c| c.1).collect();
    assert!(kinds.contains(&CheckpointKind::Best) && kinds.contains(&CheckpointKind::Last));
    assert!(kinds.contains(&CheckpointKind::Resume));
    // The last checkpoint loads and evaluates to the numbers S1 reported at its end.
    let loaded = load_model(out.last.as_ref().unwrap()).unwrap();
    assert_eq!(loaded.config, cfg);
    let (s, _) = evaluate_split(&loaded.agent, &ds, "val_unseen", 64, 12, false).unwrap();
    let reported = rep.series("val_unseen/sr").last().unwrap().1;
    assert_eq!(s.sr, reported);
}

#[test]
fn same_seed_same_first_losses_and_resume_continues_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = tiny(&ds);
    let mut full = MemoryReporter::default();
    stages::s1(
        "L",
        &cfg,
        &settings(4),
        &ds,
        &tmp.path().join("a"),
        false,
        &mut full,
    )
    .unwrap();
    // Stopped after 2 iterations (a cancel), then resumed from its resume checkpoint.
    let mut first = MemoryReporter {
        stop_after: Some(2),
        ..Default::default()
    };
    let dir = tmp.path().join("b");
    assert!(stages::s1("L", &cfg, &settings(4), &ds, &dir, false, &mut first).is_err());
    assert!(dir.join("L.resume.safetensors").is_file());
    let mut second = MemoryReporter::default();
    stages::s1("L", &cfg, &settings(4), &ds, &dir, true, &mut second).unwrap();
    let a = full.series("loss");
    let b: Vec<(usize, f64)> = first
        .series("loss")
        .into_iter()
        .chain(second.series("loss"))
        .collect();
    assert_eq!(a.len(), 4);
    assert_eq!(b.len(), 4);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.0, y.0);
        assert!(
            (x.1 - y.1).abs() < 1e-4,
            "resumed run diverged: {a:?} vs {b:?}"
        );
    }
}

#[test]
fn another_seed_gives_another_first_loss() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = tiny(&ds);
    let first_loss = |seed: u64, dir: &str| {
        let mut rep = MemoryReporter::default();
        let s = S1Settings {
            seed,
            ..settings(1)
        };
        stages::s1("L", &cfg, &s, &ds, &tmp.path().join(dir), false, &mut rep).unwrap();
        rep.series("loss")[0].1
    };
    let a = first_loss(11, "a");
    assert_eq!(
        a,
        first_loss(11, "b"),
        "same seed, same first-iteration loss"
    );
    assert_ne!(a, first_loss(12, "c"));
}

/// Model checkpoints open in Python's `safetensors` (installed by `.ci/run`): same tensor names
/// and shapes, and the agent config in the metadata.
#[test]
fn checkpoints_load_in_python_safetensors() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = tiny(&ds);
    let mut rep = MemoryReporter::default();
    let out = stages::s1(
        "L",
        &cfg,
        &settings(1),
        &ds,
        &tmp.path().join("out"),
        false,
        &mut rep,
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/check_checkpoint.py");
    let o = std::process::Command::new("python3")
        .arg(&script)
        .arg(out.last.as_ref().unwrap())
        .output()
        .expect("python3 runs");
    assert!(
        o.status.success(),
        "python could not load the checkpoint (needs `pip install safetensors numpy`, as .ci/run does): {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let back: AgentConfig = serde_json::from_value(got["config"].clone()).unwrap();
    assert_eq!(back, cfg);
    let loaded = load_model(out.last.as_ref().unwrap()).unwrap();
    let vars = loaded.varmap.data().lock().unwrap();
    let tensors = got["tensors"].as_object().unwrap();
    assert_eq!(tensors.len(), vars.len());
    for (name, var) in vars.iter() {
        let shape: Vec<usize> = serde_json::from_value(tensors[name].clone()).unwrap();
        assert_eq!(shape, var.dims(), "{name}");
    }
}

#[test]
fn teacher_forcing_only_phase_skips_the_sampling_rollout() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = tiny(&ds);
    let mut rep = MemoryReporter::default();
    let s = S1Settings {
        teacher_forcing_only: 2,
        ..settings(3)
    };
    stages::s1("L", &cfg, &s, &ds, &tmp.path().join("out"), false, &mut rep).unwrap();
    let sampled: Vec<usize> = rep.series("loss/sample").iter().map(|p| p.0).collect();
    assert_eq!(sampled, [3], "iterations 1 and 2 are teacher forcing alone");
    // In the warm-up the loss is the teacher-forcing loss itself; afterwards the weighted mix.
    let (loss, tf) = (rep.series("loss"), rep.series("loss/teacher_forcing"));
    assert_eq!(loss[0].1, tf[0].1);
    let mix = 0.2 * tf[2].1 + rep.series("loss/sample")[0].1;
    assert!((loss[2].1 - mix).abs() < 1e-5, "{} vs {mix}", loss[2].1);
}

#[test]
fn shards_compute_the_same_loss_and_step_as_one_batch() {
    // Without dropout, teacher forcing draws no randomness, so two shards must give the very
    // loss and update of the whole batch: iteration 2's loss shows the first step was equal.
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = AgentConfig {
        dropout: 0.0,
        ..tiny(&ds)
    };
    let run = |shards: usize, dir: &str| {
        let mut rep = MemoryReporter::default();
        let s = S1Settings {
            shards,
            teacher_forcing_only: 3,
            eval_every: 3,
            resume_every: 0,
            ..settings(3)
        };
        stages::s1("L", &cfg, &s, &ds, &tmp.path().join(dir), false, &mut rep).unwrap();
        rep
    };
    let one = run(1, "one");
    let two = run(2, "two");
    let (a, b) = (one.series("loss"), two.series("loss"));
    assert_eq!(a.len(), 3);
    for ((_, x), (_, y)) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-5 * x.abs().max(1.0), "{a:?} vs {b:?}");
    }
    let (ga, gb) = (one.series("grad_norm"), two.series("grad_norm"));
    assert!(
        (ga[0].1 - gb[0].1).abs() < 1e-4 * ga[0].1,
        "{ga:?} vs {gb:?}"
    );
    // With dropout the shards' own RNG streams make another, but reproducible, run.
    let cfg = tiny(&ds);
    let with_dropout = |dir: &str| {
        let mut rep = MemoryReporter::default();
        let s = S1Settings {
            shards: 2,
            ..settings(2)
        };
        stages::s1("L", &cfg, &s, &ds, &tmp.path().join(dir), false, &mut rep).unwrap();
        rep.series("loss")
    };
    assert_eq!(with_dropout("d1"), with_dropout("d2"));
}

/// The cross-entropy is summed over each episode's decisions and averaged over episodes (DUET,
/// GOAT, VLN-MAGIC), or averaged over decisions: on one batch of the whole split, before any
/// update, the two reported losses differ by exactly decisions / episodes, which a
/// teacher-forcing rollout of the same episodes counts.
#[test]
fn the_cross_entropy_is_a_sum_per_episode_unless_set_per_decision() {
    use icod_distill::model::Agent;
    use icod_distill::train::rollout::{rollout, Policy, RolloutOptions};
    use icod_distill::train::s1::LossMean;
    use rand::SeedableRng;

    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let cfg = AgentConfig {
        dropout: 0.0,
        ..tiny(&ds)
    };
    let episodes: Vec<_> = ds.split("train").unwrap().iter().collect();
    let first_loss = |mean_over: LossMean| {
        let mut rep = MemoryReporter::default();
        let s = S1Settings {
            batch_size: episodes.len(),
            teacher_forcing_only: 1,
            loss_mean_over: mean_over,
            ..settings(1)
        };
        let dir = tmp.path().join(format!("{mean_over:?}"));
        stages::s1("L", &cfg, &s, &ds, &dir, false, &mut rep).unwrap();
        rep.series("loss/teacher_forcing")[0].1
    };
    let per_episode = first_loss(LossMean::Episodes);
    let per_decision = first_loss(LossMean::Decisions);
    let (agent, _) = Agent::build(&cfg, 0, &candle::Device::Cpu).unwrap();
    let opts = RolloutOptions {
        policy: Policy::Expert,
        max_action_len: S1Settings::default().max_action_len,
        train: false,
        frozen_followers: false,
        no_instructions: false,
    };
    let (mut decisions, mut starts) = (0usize, 0usize);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    rollout(&[&agent], 0, &ds, &episodes, opts, &mut rng, |r| {
        decisions += r.active.len();
        if r.t == 0 {
            starts += r.active.len();
        }
        Ok(())
    })
    .unwrap();
    assert_eq!(starts, episodes.len());
    assert!(decisions > starts, "episodes of more than one decision");
    let ratio = per_episode / per_decision;
    let want = decisions as f64 / starts as f64;
    assert!((ratio - want).abs() < 1e-4 * want, "{ratio} vs {want}");
}
