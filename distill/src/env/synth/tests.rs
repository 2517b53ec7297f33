//! Behaviour of the generator, checked on the files it writes (read back as the loader would)
//! and, where the files cannot say it (which object a viewpoint holds), on its internals.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

use super::catalogue::{object_names, RoomKind};
use super::features::{house_features, TypeVectors};
use super::house::{House, MAX_EDGE, MIN_EDGE};
use super::*;

/// A graph read back from a connectivity file.
struct Graph {
    ids: Vec<String>,
    index: BTreeMap<String, usize>,
    pos: Vec<[f64; 3]>,
    adj: Vec<Vec<usize>>,
    visible: Vec<Vec<bool>>,
    included: Vec<bool>,
}

impl Graph {
    fn load(dir: &Path, scan: &str) -> Graph {
        let file = dir
            .join("connectivity")
            .join(format!("{scan}_connectivity.json"));
        let entries: Vec<Value> =
            serde_json::from_slice(&std::fs::read(&file).expect("connectivity file")).unwrap();
        let flags = |e: &Value, key: &str| -> Vec<bool> {
            e[key]
                .as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_bool().unwrap())
                .collect()
        };
        let ids: Vec<String> = entries
            .iter()
            .map(|e| e["image_id"].as_str().unwrap().to_string())
            .collect();
        let pos = entries
            .iter()
            .map(|e| {
                let p: Vec<f64> = e["pose"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                assert_eq!(p.len(), 16);
                [p[3], p[7], p[11]]
            })
            .collect();
        let unobstructed: Vec<Vec<bool>> =
            entries.iter().map(|e| flags(e, "unobstructed")).collect();
        Graph {
            index: ids.iter().cloned().zip(0..).collect(),
            ids,
            pos,
            adj: unobstructed
                .iter()
                .map(|row| (0..row.len()).filter(|&j| row[j]).collect())
                .collect(),
            visible: entries.iter().map(|e| flags(e, "visible")).collect(),
            included: entries
                .iter()
                .map(|e| e["included"].as_bool().unwrap())
                .collect(),
        }
    }

    fn len(&self) -> usize {
        self.ids.len()
    }

    fn dist(&self, a: usize, b: usize) -> f64 {
        let (p, q) = (self.pos[a], self.pos[b]);
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    }

    /// The test's own Dijkstra, independent of the generator's.
    fn dijkstra(&self, src: usize) -> Vec<f64> {
        let mut dist = vec![f64::INFINITY; self.len()];
        let mut done = vec![false; self.len()];
        dist[src] = 0.0;
        while let Some(u) = (0..self.len())
            .filter(|&v| !done[v] && dist[v].is_finite())
            .min_by(|&a, &b| dist[a].total_cmp(&dist[b]))
        {
            done[u] = true;
            for &v in &self.adj[u] {
                dist[v] = dist[v].min(dist[u] + self.dist(u, v));
            }
        }
        dist
    }
}

struct Dataset {
    _dir: tempfile::TempDir,
    path: PathBuf,
    summary: SynthSummary,
    splits: BTreeMap<&'static str, Vec<Value>>,
    graphs: BTreeMap<String, Graph>,
}

fn build(cfg: &SynthConfig) -> Dataset {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("synth");
    let summary = generate(cfg, &path).unwrap();
    let mut splits = BTreeMap::new();
    let mut graphs = BTreeMap::new();
    for split in ["train", "val_seen", "val_unseen"] {
        let bytes = std::fs::read(path.join(format!("R2R_{split}.json"))).unwrap();
        let items: Vec<Value> = serde_json::from_slice(&bytes).unwrap();
        for item in &items {
            let scan = item["scan"].as_str().unwrap().to_string();
            if !graphs.contains_key(&scan) {
                graphs.insert(scan.clone(), Graph::load(&path, &scan));
            }
        }
        splits.insert(split, items);
    }
    Dataset {
        _dir: dir,
        path,
        summary,
        splits,
        graphs,
    }
}

fn all_files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

fn path_nodes(g: &Graph, item: &Value) -> Vec<usize> {
    item["path"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| g.index[v.as_str().unwrap()])
        .collect()
}

fn scans(items: &[Value]) -> BTreeSet<String> {
    items
        .iter()
        .map(|i| i["scan"].as_str().unwrap().to_string())
        .collect()
}

/// Features of every viewpoint, keyed `{scan}_{viewpoint}`.
fn load_features(dir: &Path) -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(dir.join("features/views.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(name, view)| {
            assert_eq!(view.dtype(), safetensors::Dtype::F32, "{name}");
            let data = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (name, (view.shape().to_vec(), data))
        })
        .collect()
}

#[test]
fn same_seed_gives_identical_bytes_and_another_seed_differs() {
    let cfg = SynthConfig::default();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    generate(&cfg, a.path()).unwrap();
    generate(&cfg, b.path()).unwrap();
    let (fa, fb) = (all_files(a.path()), all_files(b.path()));
    assert_eq!(
        fa.len(),
        3 + 16 + 1 + 1,
        "{:?}",
        fa.keys().collect::<Vec<_>>()
    );
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (name, bytes) in &fa {
        assert!(
            bytes == &fb[name],
            "{} differs between two runs",
            name.display()
        );
    }

    let c = tempfile::tempdir().unwrap();
    generate(&SynthConfig { seed: 1, ..cfg }, c.path()).unwrap();
    let fc = all_files(c.path());
    for name in [
        "R2R_train.json",
        "R2R_val_seen.json",
        "R2R_val_unseen.json",
        "features/views.safetensors",
    ] {
        assert_ne!(
            fa[Path::new(name)],
            fc[Path::new(name)],
            "{name} same for seeds 0 and 1"
        );
    }
    let connectivity = |f: &BTreeMap<PathBuf, Vec<u8>>| -> BTreeSet<Vec<u8>> {
        f.iter()
            .filter(|(p, _)| p.starts_with("connectivity"))
            .map(|(_, b)| b.clone())
            .collect()
    };
    assert!(connectivity(&fa).is_disjoint(&connectivity(&fc)));
}

#[test]
fn graphs_are_metric_connected_and_undirected() {
    let ds = build(&SynthConfig::default());
    assert_eq!(ds.graphs.len(), ds.summary.scans);
    let mut viewpoints = 0;
    for (scan, g) in &ds.graphs {
        let n = g.len();
        viewpoints += n;
        assert!((20..=40).contains(&n), "{scan}: {n} viewpoints");
        assert!(g.included.iter().all(|&i| i));
        for a in 0..n {
            assert_eq!(g.visible[a].len(), n);
            assert!(!g.adj[a].contains(&a), "{scan}: self edge at {a}");
            for &b in &g.adj[a] {
                assert!(g.adj[b].contains(&a), "{scan}: edge {a}->{b} not symmetric");
                assert!(
                    g.visible[a][b],
                    "{scan}: {a}-{b} unobstructed but not visible"
                );
                let d = g.dist(a, b);
                assert!(
                    (MIN_EDGE..=MAX_EDGE).contains(&d),
                    "{scan}: edge {a}-{b} is {d} m"
                );
            }
            for b in 0..n {
                assert_eq!(g.visible[a][b], g.visible[b][a], "{scan}: visible {a},{b}");
            }
        }
        assert!(
            g.dijkstra(0).iter().all(|d| d.is_finite()),
            "{scan} disconnected"
        );
        let z: Vec<f64> = g.pos.iter().map(|p| p[2]).collect();
        let spread =
            z.iter().cloned().fold(f64::MIN, f64::max) - z.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread < 0.1, "{scan}: camera heights vary by {spread} m");
    }
    assert_eq!(viewpoints, ds.summary.viewpoints);
}

#[test]
fn every_path_is_an_r2r_like_shortest_path() {
    let ds = build(&SynthConfig::default());
    let mut ids = BTreeSet::new();
    for (split, items) in &ds.splits {
        for item in items {
            let g = &ds.graphs[item["scan"].as_str().unwrap()];
            let path = path_nodes(g, item);
            assert!(
                (4..=7).contains(&path.len()),
                "{split}: {} viewpoints",
                path.len()
            );
            let mut length = 0.0;
            for w in path.windows(2) {
                assert!(
                    g.adj[w[0]].contains(&w[1]),
                    "{split}: path jumps {} -> {}",
                    w[0],
                    w[1]
                );
                length += g.dist(w[0], w[1]);
            }
            let distance = item["distance"].as_f64().unwrap();
            let shortest = g.dijkstra(path[0])[path[path.len() - 1]];
            assert!(
                (distance - length).abs() < 1e-9,
                "{split}: distance {distance} vs {length}"
            );
            assert!(
                (shortest - length).abs() < 1e-9,
                "{split}: not shortest: {length} > {shortest}"
            );
            assert!((7.0..=15.0).contains(&distance), "{split}: {distance} m");
            let heading = item["heading"].as_f64().unwrap();
            assert!((0.0..std::f64::consts::TAU).contains(&heading));
            let instructions: Vec<&str> = item["instructions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|i| i.as_str().unwrap())
                .collect();
            assert_eq!(instructions.len(), 3);
            assert_eq!(
                instructions.iter().collect::<BTreeSet<_>>().len(),
                3,
                "{instructions:?}"
            );
            assert!(
                ids.insert(item["path_id"].as_u64().unwrap()),
                "path_id repeated"
            );
        }
    }
}

#[test]
fn splits_are_as_r2r_defines_them() {
    let cfg = SynthConfig::default();
    let ds = build(&cfg);
    let (train, seen, unseen) = (
        &ds.splits["train"],
        &ds.splits["val_seen"],
        &ds.splits["val_unseen"],
    );
    assert_eq!(train.len(), cfg.train_houses * cfg.paths_per_house);
    assert_eq!(seen.len(), cfg.train_houses * cfg.val_seen_paths_per_house);
    assert_eq!(
        unseen.len(),
        cfg.unseen_houses * cfg.val_unseen_paths_per_house
    );
    for (name, items) in &ds.splits {
        assert_eq!(ds.summary.paths_per_split[*name], items.len());
    }
    assert!(scans(unseen).is_disjoint(&scans(train)));
    assert!(scans(seen).is_subset(&scans(train)));
    assert_eq!(scans(train).len(), cfg.train_houses);
    assert_eq!(scans(unseen).len(), cfg.unseen_houses);
    let key = |i: &Value| (i["scan"].to_string(), i["path"].to_string());
    let train_paths: BTreeSet<_> = train.iter().map(key).collect();
    assert_eq!(train_paths.len(), train.len(), "train repeats a path");
    for item in seen {
        assert!(
            !train_paths.contains(&key(item)),
            "val_seen path is in train"
        );
    }
    let manifest: Value =
        serde_json::from_slice(&std::fs::read(ds.path.join("synth.json")).unwrap()).unwrap();
    assert_eq!(manifest["generator"], GENERATOR_VERSION);
    let recorded: SynthConfig = serde_json::from_value(manifest["config"].clone()).unwrap();
    assert_eq!(recorded, cfg);
}

#[test]
fn every_viewpoint_has_a_36_by_d_feature_tensor() {
    let cfg = SynthConfig {
        feature_dim: 24,
        train_houses: 3,
        unseen_houses: 2,
        ..SynthConfig::default()
    };
    let ds = build(&cfg);
    let feats = load_features(&ds.path);
    assert_eq!(feats.len(), ds.summary.viewpoints);
    for (scan, g) in &ds.graphs {
        for id in &g.ids {
            let (shape, data) = &feats[&format!("{scan}_{id}")];
            assert_eq!(shape, &vec![36, 24]);
            assert!(data.iter().all(|x| x.is_finite()));
        }
    }
}

#[test]
fn invalid_config_errors_name_the_field() {
    let ok = SynthConfig::default();
    let cases: Vec<(&str, SynthConfig)> = vec![
        (
            "train_houses",
            SynthConfig {
                train_houses: 0,
                ..ok.clone()
            },
        ),
        (
            "unseen_houses",
            SynthConfig {
                unseen_houses: 0,
                ..ok.clone()
            },
        ),
        (
            "paths_per_house",
            SynthConfig {
                paths_per_house: 0,
                ..ok.clone()
            },
        ),
        (
            "val_seen_paths_per_house",
            SynthConfig {
                val_seen_paths_per_house: 0,
                ..ok.clone()
            },
        ),
        (
            "val_unseen_paths_per_house",
            SynthConfig {
                val_unseen_paths_per_house: 0,
                ..ok.clone()
            },
        ),
        (
            "feature_dim",
            SynthConfig {
                feature_dim: 0,
                ..ok.clone()
            },
        ),
        (
            "feature_dim",
            SynthConfig {
                feature_dim: 1 << 20,
                ..ok.clone()
            },
        ),
        (
            "noise",
            SynthConfig {
                noise: -0.1,
                ..ok.clone()
            },
        ),
        (
            "noise",
            SynthConfig {
                noise: f32::NAN,
                ..ok.clone()
            },
        ),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (field, cfg) in cases {
        let out = dir.path().join(field);
        let err = generate(&cfg, &out).unwrap_err();
        assert!(
            matches!(&err, SynthError::InvalidConfig { field: f, .. } if *f == field),
            "{err}"
        );
        assert!(err.to_string().contains(field), "{err}");
        assert!(!out.exists(), "an invalid config wrote files");
    }
}

#[test]
fn io_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let blocker = dir.path().join("taken");
    std::fs::write(&blocker, b"not a directory").unwrap();
    let err = generate(&SynthConfig::default(), &blocker).unwrap_err();
    assert!(matches!(err, SynthError::Io { .. }), "{err}");
    assert!(err.to_string().contains("taken"), "{err}");
}

mod learnability;
