//! Seeded synthetic houses, written as a complete R2R-format dataset.
//!
//! Matterport's images cannot be shipped, yet the agent, the distillation chain, the demo and
//! the tests all need navigation data with R2R's shape and scale. This generator makes it: houses
//! of typed rooms holding landmark objects, a viewpoint graph with metric edges of 1.5–3 m (so
//! the 3 m success radius means what it means in R2R), R2R-like shortest paths of 4–7 viewpoints
//! and 7–15 m, three templated instructions per path naming rooms, objects and turns, and
//! panoramic features that encode what lies in each of the 36 view directions plus noise.
//!
//! It writes exactly what the R2R loader reads, so one loader serves real and synthetic data:
//!
//! ```text
//! OUT/R2R_train.json, R2R_val_seen.json, R2R_val_unseen.json
//! OUT/connectivity/{scan}_connectivity.json
//! OUT/features/views.safetensors            one F32 (36, feature_dim) tensor per "{scan}_{viewpoint}"
//! OUT/synth.json                            the config and the generator version
//! ```
//!
//! The splits follow R2R's: train paths in train houses, val_seen new paths in those houses,
//! val_unseen paths in houses that train never sees. Everything is drawn from ChaCha8 streams
//! derived from the seed and a label (house k's layout, path (s, g)'s wording, …), so the same
//! seed and config give byte-identical files, and a house or an episode does not change when
//! unrelated config numbers do. Files of other scans already in `OUT/connectivity` are left
//! alone; write each dataset to its own directory.

mod catalogue;
mod features;
mod house;
mod language;
#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::f64::consts::{PI, TAU};
use std::fs;
use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use catalogue::RoomKind;
use features::{TypeVectors, VIEWS};
use house::House;
use language::{Step, Turn};

/// Recorded in `synth.json`; bump when the same config would produce different files.
pub const GENERATOR_VERSION: &str = "icod-synth 1";

/// Smallest and largest feature dimension accepted: below 8, random type vectors of different
/// rooms and objects are too alike to tell apart; above 4096 the file stops being a demo.
const MIN_FEATURE_DIM: usize = 8;
const MAX_FEATURE_DIM: usize = 4096;

/// What to generate. Every count is per house; `seed` decides everything else.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    pub seed: u64,
    /// Houses whose paths form train and val_seen.
    pub train_houses: usize,
    /// Further houses, used only by val_unseen.
    pub unseen_houses: usize,
    /// Train paths per train house.
    pub paths_per_house: usize,
    /// val_seen paths per train house (never a train path).
    pub val_seen_paths_per_house: usize,
    /// val_unseen paths per unseen house.
    pub val_unseen_paths_per_house: usize,
    /// Width of each view feature.
    pub feature_dim: usize,
    /// Standard deviation of the Gaussian noise added to every feature component (the signal of
    /// a view has norm about 1–2).
    pub noise: f32,
}

impl Default for SynthConfig {
    /// Demo-sized: 1440 train, 216 val_seen and 240 val_unseen episodes over 16 houses, written
    /// in a fraction of a second; enough for a tiny agent to learn to read instructions in a few
    /// CPU minutes.
    fn default() -> Self {
        SynthConfig {
            seed: 0,
            train_houses: 12,
            unseen_houses: 4,
            paths_per_house: 40,
            val_seen_paths_per_house: 6,
            val_unseen_paths_per_house: 20,
            feature_dim: 64,
            noise: 0.1,
        }
    }
}

impl SynthConfig {
    /// Checks every field, naming the first that is out of range.
    pub fn validate(&self) -> Result<(), SynthError> {
        let at_least_one = [
            ("train_houses", self.train_houses),
            ("unseen_houses", self.unseen_houses),
            ("paths_per_house", self.paths_per_house),
            ("val_seen_paths_per_house", self.val_seen_paths_per_house),
            (
                "val_unseen_paths_per_house",
                self.val_unseen_paths_per_house,
            ),
        ];
        for (field, value) in at_least_one {
            if value == 0 {
                return Err(SynthError::InvalidConfig {
                    field,
                    reason: "must be at least 1 (every split needs episodes)".into(),
                });
            }
        }
        if !(MIN_FEATURE_DIM..=MAX_FEATURE_DIM).contains(&self.feature_dim) {
            return Err(SynthError::InvalidConfig {
                field: "feature_dim",
                reason: format!(
                    "is {}, must be in {MIN_FEATURE_DIM}..={MAX_FEATURE_DIM}",
                    self.feature_dim
                ),
            });
        }
        if !self.noise.is_finite() || self.noise < 0.0 {
            return Err(SynthError::InvalidConfig {
                field: "noise",
                reason: format!("is {}, must be a finite standard deviation ≥ 0", self.noise),
            });
        }
        Ok(())
    }
}

/// What was written.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SynthSummary {
    /// Houses (train and unseen).
    pub scans: usize,
    /// Viewpoints over all houses (= feature tensors).
    pub viewpoints: usize,
    /// Paths per split, keyed `train`, `val_seen`, `val_unseen`; three episodes each.
    pub paths_per_split: BTreeMap<String, usize>,
}

/// Why a dataset was not written. Nothing is written for an invalid config.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A config field is out of range; `field` is its name as in [`SynthConfig`] and the CLI.
    #[error("invalid synthetic dataset config: `{field}` {reason}")]
    InvalidConfig { field: &'static str, reason: String },
    /// A file or directory could not be created or written; the OS error is the source.
    #[error("cannot write {}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Serialising a file's content failed (not expected for valid data).
    #[error("cannot encode {}: {reason}", .path.display())]
    Encode { path: PathBuf, reason: String },
}

/// One R2R annotation, fields in R2R's order.
#[derive(Serialize)]
struct R2rPath {
    distance: f64,
    scan: String,
    path_id: u64,
    path: Vec<String>,
    heading: f64,
    instructions: Vec<String>,
}

/// One entry of a Matterport-style `{scan}_connectivity.json`.
#[derive(Serialize)]
struct ConnectivityEntry<'a> {
    image_id: &'a str,
    pose: [f64; 16],
    included: bool,
    visible: &'a [bool],
    unobstructed: Vec<bool>,
    height: f64,
}

#[derive(Serialize)]
struct Manifest<'a> {
    generator: &'static str,
    config: &'a SynthConfig,
    summary: &'a SynthSummary,
    scans: BTreeMap<&'static str, Vec<&'a str>>,
    features: FeatureManifest,
}

#[derive(Serialize)]
struct FeatureManifest {
    file: &'static str,
    views: usize,
    dim: usize,
}

/// A ChaCha8 stream for one purpose: seeded from sha256(seed, label, index), so streams for
/// different houses and episodes are independent and stable.
fn sub_rng(seed: u64, label: &str, index: u64) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(label.as_bytes());
    h.update(index.to_le_bytes());
    let digest = h.finalize();
    let mut word = [0u8; 8];
    word.copy_from_slice(&digest[..8]);
    ChaCha8Rng::seed_from_u64(u64::from_le_bytes(word))
}

/// Heading from `from` to `to`, clockwise from +y, as the loader and Matterport define it.
pub(crate) fn heading_between(from: [f64; 3], to: [f64; 3]) -> f64 {
    (to[0] - from[0]).atan2(to[1] - from[1])
}

/// The 30° heading sector (0–11) a heading falls in: `round(heading / 30°) mod 12`.
pub(crate) fn view_sector(heading: f64) -> usize {
    ((heading / (PI / 6.0)).round() as i64).rem_euclid(12) as usize
}

/// An angle wrapped to (−π, π].
fn wrap_angle(a: f64) -> f64 {
    let w = a.rem_euclid(TAU);
    if w > PI {
        w - TAU
    } else {
        w
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    fs::write(path, bytes).map_err(|source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn to_json<T: Serialize>(path: &Path, value: &T, pretty: bool) -> Result<Vec<u8>, SynthError> {
    let encoded = if pretty {
        serde_json::to_vec_pretty(value)
    } else {
        serde_json::to_vec(value)
    };
    encoded.map_err(|e| SynthError::Encode {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The annotation for `path` in `house`: a random initial heading (rounded to 10⁻⁴ rad, as the
/// poses are to 10⁻⁴ m) and three instructions whose turns are measured from it.
fn episode(
    seed: u64,
    house: &House,
    objects: &[&'static str],
    path: &[usize],
    distance: f64,
    path_id: u64,
) -> R2rPath {
    let (start, goal) = (path[0], path[path.len() - 1]);
    let mut rng = sub_rng(seed, &format!("episode/{}/{start}/{goal}", house.scan), 0);
    let heading = (rng.gen_range(0.0..TAU) * 1e4).round() / 1e4;
    let heading = if heading >= TAU { 0.0 } else { heading };
    let kind = |v: usize| house.rooms[house.viewpoints[v].room].kind;
    let steps: Vec<Step> = path
        .windows(2)
        .enumerate()
        .map(|(t, w)| {
            let (a, b) = (w[0], w[1]);
            let before = if t == 0 {
                heading
            } else {
                house.heading(path[t - 1], a)
            };
            Step {
                turn: Turn::classify(wrap_angle(house.heading(a, b) - before)),
                entered: (house.viewpoints[a].room != house.viewpoints[b].room).then(|| kind(b)),
                room: kind(b),
                object: objects[house.viewpoints[b].object],
            }
        })
        .collect();
    R2rPath {
        distance,
        scan: house.scan.clone(),
        path_id,
        path: path
            .iter()
            .map(|&v| house.viewpoints[v].id.clone())
            .collect(),
        heading,
        instructions: language::instructions(&steps, &mut rng),
    }
}

/// Up to `want` distinct paths of `house`, in a seeded random order, after skipping `skip`.
fn take_paths(
    candidates: &[(Vec<usize>, f64)],
    skip: usize,
    want: usize,
    house: &House,
    field: &str,
) -> Vec<(Vec<usize>, f64)> {
    let available = candidates.len().saturating_sub(skip);
    if available < want {
        tracing::warn!(
            scan = %house.scan,
            available,
            requested = want,
            "{field}: the house has fewer distinct R2R-like paths than requested; taking all"
        );
    }
    candidates.iter().skip(skip).take(want).cloned().collect()
}

/// Generates the dataset described by `cfg` into `out` (created if missing), overwriting the
/// files it writes. A house offering fewer distinct paths than requested gives all it has (with
/// a warning; the summary has the real counts): every house offers at least 60.
pub fn generate(cfg: &SynthConfig, out: &Path) -> Result<SynthSummary, SynthError> {
    cfg.validate()?;
    let seed = cfg.seed;
    let objects = catalogue::object_names();
    let types = TypeVectors::draw(
        &mut sub_rng(seed, "types", 0),
        cfg.feature_dim,
        RoomKind::ALL.len(),
        objects.len(),
    );
    let total = cfg.train_houses + cfg.unseen_houses;
    let houses: Vec<House> = (0..total)
        .map(|k| {
            let scan = format!("synth_s{seed}_h{k}");
            House::generate(&mut sub_rng(seed, "house", k as u64), &scan, &objects)
        })
        .collect();

    // Paths per house: shuffled candidates; train takes the first, val_seen the next, so the
    // two never share a path. Unseen houses serve val_unseen only.
    let mut chosen: [Vec<(usize, Vec<usize>, f64)>; 3] = Default::default();
    for (k, house) in houses.iter().enumerate() {
        let mut candidates = house.candidate_paths();
        candidates.shuffle(&mut sub_rng(seed, "paths", k as u64));
        let picks = if k < cfg.train_houses {
            let train = take_paths(
                &candidates,
                0,
                cfg.paths_per_house,
                house,
                "paths_per_house",
            );
            let seen = take_paths(
                &candidates,
                train.len(),
                cfg.val_seen_paths_per_house,
                house,
                "val_seen_paths_per_house",
            );
            [train, seen, Vec::new()]
        } else {
            let unseen = take_paths(
                &candidates,
                0,
                cfg.val_unseen_paths_per_house,
                house,
                "val_unseen_paths_per_house",
            );
            [Vec::new(), Vec::new(), unseen]
        };
        for (split, paths) in chosen.iter_mut().zip(picks) {
            split.extend(paths.into_iter().map(|(p, d)| (k, p, d)));
        }
    }

    let dirs = [
        out.to_path_buf(),
        out.join("connectivity"),
        out.join("features"),
    ];
    for dir in &dirs {
        fs::create_dir_all(dir).map_err(|source| SynthError::Io {
            path: dir.clone(),
            source,
        })?;
    }

    // Annotations; path ids run through train, val_seen, val_unseen.
    let split_names = ["train", "val_seen", "val_unseen"];
    let mut next_id = 1u64;
    let mut paths_per_split = BTreeMap::new();
    for (name, paths) in split_names.iter().zip(&chosen) {
        let annotations: Vec<R2rPath> = paths
            .iter()
            .map(|(k, path, distance)| {
                let id = next_id;
                next_id += 1;
                episode(seed, &houses[*k], &objects, path, *distance, id)
            })
            .collect();
        let file = out.join(format!("R2R_{name}.json"));
        write(&file, &to_json(&file, &annotations, false)?)?;
        paths_per_split.insert((*name).to_string(), annotations.len());
    }

    // Connectivity, Matterport-style: identity rotation, position in the last column.
    for house in &houses {
        let entries: Vec<ConnectivityEntry> = house
            .viewpoints
            .iter()
            .enumerate()
            .map(|(i, vp)| {
                let [x, y, z] = vp.pos;
                ConnectivityEntry {
                    image_id: &vp.id,
                    pose: [
                        1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0,
                    ],
                    included: true,
                    visible: &house.visible[i],
                    unobstructed: (0..house.len())
                        .map(|j| house.adj[i].binary_search(&j).is_ok())
                        .collect(),
                    height: z,
                }
            })
            .collect();
        let file = out
            .join("connectivity")
            .join(format!("{}_connectivity.json", house.scan));
        write(&file, &to_json(&file, &entries, false)?)?;
    }

    // Features: safetensors orders tensors by name, so the file does not depend on ours.
    let mut tensors: Vec<(String, Vec<u8>)> = Vec::new();
    for (k, house) in houses.iter().enumerate() {
        let feats = features::house_features(
            house,
            &types,
            cfg.noise,
            &mut sub_rng(seed, "features", k as u64),
        );
        for (vp, feat) in house.viewpoints.iter().zip(feats) {
            let bytes = feat.iter().flat_map(|x| x.to_le_bytes()).collect();
            tensors.push((format!("{}_{}", house.scan, vp.id), bytes));
        }
    }
    let file = out.join("features").join("views.safetensors");
    let encode_err = |e: safetensors::SafeTensorError| SynthError::Encode {
        path: file.clone(),
        reason: e.to_string(),
    };
    let views = tensors
        .iter()
        .map(|(key, bytes)| {
            TensorView::new(Dtype::F32, vec![VIEWS, cfg.feature_dim], bytes)
                .map(|view| (key.as_str(), view))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(encode_err)?;
    let bytes = safetensors::tensor::serialize(views, None).map_err(encode_err)?;
    write(&file, &bytes)?;

    let summary = SynthSummary {
        scans: houses.len(),
        viewpoints: houses.iter().map(House::len).sum(),
        paths_per_split,
    };
    let scan_names = |range: std::ops::Range<usize>| -> Vec<&str> {
        houses[range].iter().map(|h| h.scan.as_str()).collect()
    };
    let manifest = Manifest {
        generator: GENERATOR_VERSION,
        config: cfg,
        summary: &summary,
        scans: BTreeMap::from([
            ("train", scan_names(0..cfg.train_houses)),
            ("val_seen", scan_names(0..cfg.train_houses)),
            ("val_unseen", scan_names(cfg.train_houses..total)),
        ]),
        features: FeatureManifest {
            file: "features/views.safetensors",
            views: VIEWS,
            dim: cfg.feature_dim,
        },
    };
    let file = out.join("synth.json");
    write(&file, &to_json(&file, &manifest, true)?)?;
    Ok(summary)
}
