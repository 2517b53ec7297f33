//! Small synthetic datasets and tiny models sized to them, shared by the training tests.
//! Included with `#[path = "common/synth.rs"] mod synth;` by the tests that need only these.

use std::path::Path;

use icod_distill::env::synth::{generate, SynthConfig};
use icod_distill::env::Dataset;
use icod_distill::model::AgentConfig;

/// `train_houses` training houses and one unseen house, `paths_per_house` paths each, from
/// `seed`, generated into `dir` and loaded.
pub fn small_dataset(
    dir: &Path,
    seed: u64,
    train_houses: usize,
    paths_per_house: usize,
) -> Dataset {
    let cfg = SynthConfig {
        seed,
        train_houses,
        unseen_houses: 1,
        paths_per_house,
        ..SynthConfig::default()
    };
    generate(&cfg, dir).unwrap();
    Dataset::load(dir).unwrap()
}

/// The model `preset` with the dataset's vocabulary and feature width.
pub fn preset_for(ds: &Dataset, preset: &str) -> AgentConfig {
    AgentConfig::preset(preset)
        .unwrap()
        .with_vocab(ds.vocab_size())
        .with_feat_dim(ds.features().unwrap().dim())
}
