//! Grounding pre-training (`train::grounding`) on a small synthetic dataset: the loss at
//! initialisation, which variables it trains, that it learns, and how S1 runs it.

#[path = "common/stages.rs"]
mod stages;
#[path = "common/synth.rs"]
mod synth;

use std::path::Path;

use candle::Device;
use icod_distill::env::{Dataset, Episode};
use icod_distill::model::{Agent, AgentConfig};
use icod_distill::train::grounding::{grounding_grads, grounding_loss, GROUNDING_CHUNK_VIEWS};
use icod_distill::train::optim::{AdamW, AdamWConfig};
use icod_distill::train::s1::S1Settings;
use icod_distill::train::trainer::named_vars;
use icod_distill::train::MemoryReporter;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn small_dataset(dir: &Path) -> Dataset {
    synth::small_dataset(dir, 4, 2, 6)
}

fn tiny(ds: &Dataset) -> AgentConfig {
    synth::preset_for(ds, "tiny-m")
}

/// Steps of an episode's reference path whose viewpoints are adjacent: the views scored.
fn path_steps(ds: &Dataset, e: &Episode) -> usize {
    let g = ds.graph(&e.scan).unwrap();
    e.path
        .windows(2)
        .filter(|p| g.are_adjacent(g.node(&p[0]).unwrap(), g.node(&p[1]).unwrap()))
        .count()
}

#[test]
fn at_initialisation_the_loss_is_the_log_of_the_instructions_a_view_is_told_apart_from() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(tmp.path());
    let (agent, _) = Agent::build(&tiny(&ds), 1, &Device::Cpu).unwrap();
    // Six episodes: two paths' three instructions each. Instructions of a view's own path are
    // not wrong answers, so each view chooses among 1 + 3 instructions.
    let train = ds.split("train").unwrap();
    let first = &train[0];
    let other = train.iter().find(|e| e.path_id != first.path_id).unwrap();
    let batch: Vec<&Episode> = train
        .iter()
        .filter(|e| e.path_id == first.path_id || e.path_id == other.path_id)
        .collect();
    assert_eq!(batch.len(), 6, "three instructions per path");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let g = grounding_loss(&agent, &ds, &batch, false, &mut rng).unwrap();
    let want_views: usize = batch.iter().map(|e| path_steps(&ds, e)).sum();
    assert_eq!(g.views, want_views);
    // Initial weights are small (std 0.02), so every score is close to equal.
    let loss = g.loss.to_scalar::<f32>().unwrap();
    assert!((loss - 4f32.ln()).abs() < 0.05, "loss {loss} vs ln 4");
    assert!((0.0..=1.0).contains(&g.accuracy));
}

#[test]
fn grounding_trains_the_encoders_and_the_first_cross_attention_and_nothing_else() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(tmp.path());
    let (agent, varmap) = Agent::build(&tiny(&ds), 2, &Device::Cpu).unwrap();
    let batch: Vec<&Episode> = ds.split("train").unwrap().iter().take(8).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let g = grounding_loss(&agent, &ds, &batch, true, &mut rng).unwrap();
    let grads = g.loss.backward().unwrap();
    let trained = |name: &str| {
        let first_cross = |enc: &str| {
            [".query.", ".key."].iter().any(|p| {
                name.starts_with(&format!("{enc}.encoder.layer.0.cross_attention.self"))
                    && name.contains(p)
            })
        };
        (name.starts_with("text.") || name.starts_with("visual."))
            && !name.starts_with("visual.gaa")
            || name.starts_with("local.embeddings.")
            || name.starts_with("global.embeddings.")
            || first_cross("local")
            || first_cross("global")
    };
    let mut checked = 0;
    for (name, var) in named_vars(&varmap) {
        let norm = icod_distill::kd::grad_abs_sum(&grads, var.as_tensor())
            .unwrap()
            .unwrap_or(0.0);
        if trained(&name) {
            assert!(norm > 0.0, "{name} gets no gradient from grounding");
            checked += 1;
        } else {
            assert_eq!(norm, 0.0, "{name} should not be trained by grounding");
        }
    }
    assert!(checked > 20, "{checked} variables trained");
}

/// The gradient `grounding_grads` computes in chunks of views on shards — each chunk through a
/// detached copy of the instructions' encoding, pushed through the text encoder at the end —
/// is the gradient of the whole batch's loss at once (dropout off, so both see the same
/// network).
#[test]
fn chunked_and_sharded_grounding_gradients_are_the_whole_batchs() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(tmp.path());
    let mut cfg = tiny(&ds);
    cfg.dropout = 0.0;
    cfg.attn_dropout = 0.0;
    let (agent, varmap) = Agent::build(&cfg, 5, &Device::Cpu).unwrap();
    let batch: Vec<&Episode> = ds.split("train").unwrap().iter().collect();
    let views: usize = batch.iter().map(|e| path_steps(&ds, e)).sum();
    assert!(
        views > 2 * GROUNDING_CHUNK_VIEWS,
        "{views} views: more than one chunk per shard"
    );
    let whole =
        grounding_loss(&agent, &ds, &batch, true, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    let want = whole.loss.backward().unwrap();
    let vars: Vec<_> = named_vars(&varmap);
    let var_list: Vec<_> = vars.iter().map(|(_, v)| v.clone()).collect();
    for shards in [1, 2] {
        let got = grounding_grads(
            &agent,
            &var_list,
            &ds,
            &batch,
            shards,
            &mut ChaCha8Rng::seed_from_u64(0),
        )
        .unwrap();
        let loss = whole.loss.to_scalar::<f32>().unwrap() as f64;
        assert!(
            (got.loss - loss).abs() < 1e-5 * loss,
            "{} vs {loss}",
            got.loss
        );
        assert!((got.accuracy - whole.accuracy).abs() < 1e-12);
        // N.B. a few gradients are rounding around an exact 0 (a bias every score shifts
        // alike): each is compared at the larger of its own scale and 1 % of the largest.
        let max_abs = |t: &candle::Tensor| {
            t.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let largest = vars
            .iter()
            .filter_map(|(_, v)| want.get(v.as_tensor()).map(max_abs))
            .fold(0f32, f32::max);
        assert!(largest > 0.0);
        let mut compared = 0;
        for (name, var) in &vars {
            let Some(w) = want.get(var.as_tensor()) else {
                assert!(
                    got.grads.get(var.as_tensor()).is_none(),
                    "{name}: a gradient from nowhere"
                );
                continue;
            };
            let g = got
                .grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let scale = max_abs(w).max(1e-2 * largest);
            let diff = max_abs(&(g - w).unwrap());
            assert!(
                diff <= 1e-4 * scale,
                "{name} on {shards} shards: {diff} of {scale}"
            );
            compared += 1;
        }
        assert!(compared > 20, "{compared} gradients compared");
    }
}

#[test]
fn a_few_steps_on_one_batch_lower_the_loss_and_raise_the_accuracy() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(tmp.path());
    let (agent, varmap) = Agent::build(&tiny(&ds), 3, &Device::Cpu).unwrap();
    let batch: Vec<&Episode> = ds.split("train").unwrap().iter().take(12).collect();
    let cfg = AdamWConfig {
        lr: 3e-3,
        warmup_steps: 0,
        ..AdamWConfig::from_stage(&S1Settings::default())
    };
    let mut opt = AdamW::new(named_vars(&varmap), cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let eval = |rng: &mut ChaCha8Rng| {
        let g = grounding_loss(&agent, &ds, &batch, false, rng).unwrap();
        (g.loss.to_scalar::<f32>().unwrap(), g.accuracy)
    };
    let (before, acc_before) = eval(&mut rng);
    for _ in 0..30 {
        let g = grounding_loss(&agent, &ds, &batch, true, &mut rng).unwrap();
        opt.backward_step(&g.loss).unwrap();
    }
    let (after, acc_after) = eval(&mut rng);
    assert!(after < before * 0.8, "loss {before} → {after}");
    assert!(
        acc_after > acc_before,
        "accuracy {acc_before} → {acc_after}"
    );
}

#[test]
fn s1_grounds_first_then_imitates_and_validates_only_after_grounding() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = small_dataset(&tmp.path().join("data"));
    let settings = S1Settings {
        iterations: 4,
        grounding_iterations: 2,
        grounding_batch_size: 6,
        batch_size: 3,
        eval_every: 1,
        eval_episodes: 6,
        resume_every: 0,
        seed: 9,
        ..S1Settings::default()
    };
    let run = |dir: &str| {
        let mut rep = MemoryReporter::default();
        stages::s1(
            "L",
            &tiny(&ds),
            &settings,
            &ds,
            &tmp.path().join(dir),
            false,
            &mut rep,
        )
        .unwrap();
        rep
    };
    let rep = run("a");
    let iterations = |key: &str| rep.series(key).iter().map(|p| p.0).collect::<Vec<_>>();
    assert_eq!(iterations("loss/grounding"), [1, 2]);
    assert_eq!(iterations("grounding/accuracy"), [1, 2]);
    assert_eq!(
        iterations("loss"),
        [3, 4],
        "imitation learning after grounding"
    );
    assert_eq!(
        iterations("val_unseen/sr"),
        [3, 4],
        "no validation while grounding"
    );
    assert_eq!(
        iterations("lr"),
        [1, 2, 3, 4],
        "one optimizer over both phases"
    );
    // Same seed, same grounding losses.
    let again = run("b");
    assert_eq!(rep.series("loss/grounding"), again.series("loss/grounding"));
    assert_eq!(rep.series("loss"), again.series("loss"));
}
