//! The R2R-format loader against a tiny fixture written by h5py (`fixtures/make_tiny.py`),
//! against the real R2R val_unseen annotations and Matterport graphs vendored in
//! `data/r2r-val-unseen`, and — when `ICOD_R2R_DIR` names a full R2R folder — against all three
//! splits and all 90 graphs.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use icod_distill::env::dataset::{connectivity_file, load_graphs, read_annotations};
use icod_distill::env::{Dataset, EnvError, NavGraph};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny")
}

use common::r2r_data::{full_r2r, vendored_r2r};

/// Copies the fixture to a temporary directory so a test can damage it.
fn copy_fixture() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(&fixture(), tmp.path());
    tmp
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

#[test]
fn tiny_fixture_loads_with_episodes_per_instruction() {
    let ds = Dataset::load(&fixture()).unwrap();
    assert_eq!(ds.split_names(), ["train", "val_seen", "val_unseen"]);
    let train = ds.split("train").unwrap();
    assert_eq!(train.len(), 2);
    assert_eq!(train[0].instr_id, "1_0");
    assert_eq!(train[1].instr_id, "1_1");
    assert_eq!(train[1].instruction, "Go past the table and stop.");
    let unseen = ds.split("val_unseen").unwrap();
    let ids: Vec<&str> = unseen.iter().map(|e| e.instr_id.as_str()).collect();
    assert_eq!(ids, ["3_0", "3_1", "3_2"]);
    assert_eq!(unseen[0].start(), "vpd");
    assert_eq!(unseen[0].goal(), "vpc");
    // Words of val come from the train vocabulary; unknown ones map to [UNK] = 1.
    let icod_distill::env::TextTokenizer::Words(vocab) = ds.vocab() else {
        panic!("plain R2R text without a tokenizer reads with the word vocabulary")
    };
    let kitchen = &unseen[0].tokens;
    assert_eq!(kitchen[0], 2, "[CLS] first");
    assert_eq!(*kitchen.last().unwrap(), 3, "[SEP] last");
    assert!(
        kitchen.contains(&1),
        "'back' and 'kitchen' are not in train: {kitchen:?}"
    );
    // "." and "the" occur twice in train, so they come first, ties in alphabetical order.
    assert_eq!((vocab.id("."), vocab.id("the")), (4, 5));
    let err = ds.split("test").unwrap_err().to_string();
    assert!(err.contains("no split \"test\""), "{err}");
}

#[test]
fn tiny_graph_excludes_unincluded_viewpoints() {
    let ds = Dataset::load(&fixture()).unwrap();
    let g = ds.graph("tinyscan").unwrap();
    assert_eq!(g.len(), 4);
    assert!(g.node("vpe").is_none());
    let (a, d) = (g.node("vpa").unwrap(), g.node("vpd").unwrap());
    assert_eq!(g.distance(a, d), 6.0);
    assert_eq!(g.shortest_path(a, d).unwrap().len(), 4);
    // b → c points along +y: heading 0, the level row, view 12.
    let b = g.node("vpb").unwrap();
    let to_c = g
        .neighbours(b)
        .iter()
        .find(|n| g.viewpoint(n.node).id == "vpc")
        .unwrap();
    assert_eq!(to_c.view_index, 12);
    assert_eq!(to_c.length, 2.0);
    // c → d points along +x: heading 90°, view 15.
    let c = g.node("vpc").unwrap();
    let to_d = g.neighbours(c).iter().find(|n| n.node == d).unwrap();
    assert_eq!(to_d.view_index, 15);
}

#[test]
fn hdf5_features_written_by_h5py_read_bit_exactly() {
    let ds = Dataset::load(&fixture()).unwrap();
    let store = ds.features().expect("features/views.hdf5 is there");
    assert_eq!(store.dim(), 8);
    assert_eq!(store.len(), 4);
    let expected: BTreeMap<String, Vec<f64>> = serde_json::from_str(
        &std::fs::read_to_string(fixture().join("../tiny_features_expected.json")).unwrap(),
    )
    .unwrap();
    // vpa contiguous f32, vpb gzip-chunked, vpc float64 with attributes, vpd shuffle+gzip.
    for (vp, values) in expected {
        let got = store.get("tinyscan", &vp).unwrap();
        let want: Vec<f32> = values.iter().map(|&v| v as f32).collect();
        assert_eq!(got, want.as_slice(), "viewpoint {vp}");
    }
    let err = store.get("tinyscan", "vpe").unwrap_err().to_string();
    assert!(
        err.contains("tinyscan_vpe") && err.contains("views.hdf5"),
        "{err}"
    );
}

#[test]
fn safetensors_features_are_read_and_missing_keys_are_named() {
    let tmp = copy_fixture();
    let ds = Dataset::load(&fixture()).unwrap();
    let store = ds.features().unwrap();
    // Rewrite the features as safetensors without vpd.
    std::fs::remove_file(tmp.path().join("features/views.hdf5")).unwrap();
    let mut tensors = Vec::new();
    for vp in ["vpa", "vpb", "vpc"] {
        let bytes: Vec<u8> = store
            .get("tinyscan", vp)
            .unwrap()
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        tensors.push((format!("tinyscan_{vp}"), bytes));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(k, b)| {
            let view =
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![36, 8], b)
                    .unwrap();
            (k.clone(), view)
        })
        .collect();
    let file = tmp.path().join("features/views.safetensors");
    safetensors::serialize_to_file(views, None, &file).unwrap();
    let err = Dataset::load(tmp.path()).unwrap_err();
    match &err {
        EnvError::MissingFeatures { key, viewpoint, .. } => {
            assert_eq!(key, "tinyscan_vpd");
            assert_eq!(viewpoint, "vpd");
        }
        other => panic!("expected MissingFeatures, got {other}"),
    }
    assert!(err.to_string().contains("views.safetensors"), "{err}");
}

#[test]
fn paths_through_unknown_viewpoints_and_scans_are_named() {
    let tmp = copy_fixture();
    let file = tmp.path().join("R2R_val_seen.json");
    std::fs::write(
        &file,
        r#"[{"path_id": 9, "scan": "tinyscan", "path": ["vpb", "nowhere"], "heading": 0, "instructions": ["x"]}]"#,
    )
    .unwrap();
    let err = Dataset::load(tmp.path()).unwrap_err().to_string();
    assert!(
        err.contains("R2R_val_seen.json") && err.contains("path 9") && err.contains("nowhere"),
        "{err}"
    );
    std::fs::write(
        &file,
        r#"[{"path_id": 9, "scan": "otherscan", "path": ["vpb"], "heading": 0, "instructions": ["x"]}]"#,
    )
    .unwrap();
    let err = Dataset::load(tmp.path()).unwrap_err().to_string();
    assert!(
        err.contains("otherscan") && err.contains("no connectivity file"),
        "{err}"
    );
}

#[test]
fn malformed_json_reports_file_and_line() {
    let tmp = copy_fixture();
    let file = tmp.path().join("R2R_train.json");
    std::fs::write(&file, "[\n  {\"path_id\": 1,\n   \"scan\": }\n]").unwrap();
    let err = Dataset::load(tmp.path()).unwrap_err();
    match &err {
        EnvError::Json { line, path, .. } => {
            assert_eq!(*line, 3);
            assert!(path.ends_with("R2R_train.json"));
        }
        other => panic!("expected a JSON error, got {other}"),
    }
    // A wrong type is malformed too, and also carries its line.
    std::fs::write(&file, "[\n{\"path_id\": \"one\", \"scan\": \"tinyscan\"}]").unwrap();
    let err = Dataset::load(tmp.path()).unwrap_err().to_string();
    assert!(err.contains("line 2"), "{err}");
}

#[test]
fn fingerprint_is_stable_and_sees_every_file() {
    let a = Dataset::load(&fixture()).unwrap();
    let tmp = copy_fixture();
    let b = Dataset::load(tmp.path()).unwrap();
    assert_eq!(a.fingerprint(), b.fingerprint(), "location does not matter");
    assert_eq!(a.fingerprint().len(), 64);
    // Change one byte of the connectivity file: the fingerprint changes.
    let conn = connectivity_file(&tmp.path().join("connectivity"), "tinyscan");
    let text = std::fs::read_to_string(&conn)
        .unwrap()
        .replacen("1.5", "1.6", 1);
    std::fs::write(&conn, text).unwrap();
    let c = Dataset::load(tmp.path()).unwrap();
    assert_ne!(a.fingerprint(), c.fingerprint());
}

#[test]
fn instr_encodings_replace_the_vocabulary_when_present() {
    let tmp = copy_fixture();
    for split in ["train", "val_seen", "val_unseen"] {
        let file = tmp.path().join(format!("R2R_{split}.json"));
        let mut recs = read_annotations(&file).unwrap();
        for r in &mut recs {
            r.instr_encodings = Some(
                (0..r.instructions.len())
                    .map(|j| vec![0, 100 + j as i64, 2])
                    .collect(),
            );
        }
        std::fs::write(&file, serde_json::to_string(&recs).unwrap()).unwrap();
    }
    let ds = Dataset::load(tmp.path()).unwrap();
    assert!(ds.uses_encodings());
    assert_eq!(ds.split("val_unseen").unwrap()[2].tokens, vec![0, 102, 2]);
    assert_eq!(ds.vocab_size(), 103);
}

/// `(paths, episodes, scans)` of each split.
fn split_sizes(ds: &Dataset) -> BTreeMap<String, (usize, usize, usize)> {
    ds.stats()
        .splits
        .iter()
        .map(|s| (s.name.clone(), (s.paths, s.episodes, s.scans)))
        .collect()
}

fn scans_of(ds: &Dataset, split: &str) -> BTreeSet<String> {
    ds.records(split)
        .unwrap()
        .iter()
        .map(|r| r.scan.clone())
        .collect()
}

#[test]
fn vendored_val_unseen_has_the_published_size_and_distances() {
    let ds = Dataset::load(&vendored_r2r()).unwrap();
    let sizes = split_sizes(&ds);
    assert_eq!(sizes.len(), 1, "only val_unseen is vendored: {sizes:?}");
    assert_eq!(sizes["val_unseen"], (783, 2349, 11));
    assert_eq!(ds.graphs().len(), 11);
    assert_eq!(ds.stats().feature_dim, None);
    // R2R's `distance` field is the length of the reference path along its edges (rounded to
    // cm), and never shorter than the shortest path between its ends.
    for r in ds.records("val_unseen").unwrap() {
        let g = ds.graph(&r.scan).unwrap();
        let nodes: Vec<usize> = r.path.iter().map(|v| g.node(v).unwrap()).collect();
        let along: f64 = nodes.windows(2).map(|w| g.distance(w[0], w[1])).sum();
        let given = r.distance.expect("R2R gives distance");
        assert!(
            (along - given).abs() <= 0.005 + 1e-9,
            "path {}: {along} vs {given}",
            r.path_id
        );
        assert!(g.distance(nodes[0], *nodes.last().unwrap()) <= along + 1e-9);
    }
}

#[test]
fn full_r2r_splits_have_the_published_sizes() {
    let Some(dir) = full_r2r("full_r2r_splits_have_the_published_sizes") else {
        return;
    };
    let ds = Dataset::load(&dir).unwrap();
    let sizes = split_sizes(&ds);
    assert_eq!(sizes["train"], (4675, 14039, 61));
    assert_eq!(sizes["val_seen"], (340, 1021, 56));
    assert_eq!(sizes["val_unseen"], (783, 2349, 11));
    // val_unseen scans never occur in train, and val_seen's all do.
    let (train, seen, unseen) = (
        scans_of(&ds, "train"),
        scans_of(&ds, "val_seen"),
        scans_of(&ds, "val_unseen"),
    );
    assert!(train.is_disjoint(&unseen));
    assert!(seen.is_subset(&train));
    // The vendored val_unseen is the full release's, byte for byte.
    let vendored = vendored_r2r().join("R2R_val_unseen.json");
    assert_eq!(
        std::fs::read(&vendored).unwrap(),
        std::fs::read(dir.join("R2R_val_unseen.json")).unwrap(),
        "{} differs from the full release's",
        vendored.display()
    );
}

/// Every edge has its reverse with the same length, no edge is shorter than the shortest path
/// it stands for, and following next hops walks exactly the shortest distance.
fn assert_graphs_consistent(dir: &Path, scans: &[String]) {
    let graphs = load_graphs(dir, scans.iter().map(String::as_str)).unwrap();
    assert_eq!(graphs.len(), scans.len());
    for (scan, g) in &graphs {
        let g: &NavGraph = g;
        for a in 0..g.len() {
            for nb in g.neighbours(a) {
                assert!(
                    g.are_adjacent(nb.node, a),
                    "{scan}: edge {a}->{} has no reverse",
                    nb.node
                );
                assert!((g.distance(a, nb.node) - g.distance(nb.node, a)).abs() < 1e-9);
                assert!(g.distance(a, nb.node) <= nb.length + 1e-12);
            }
        }
        // Checked from one source.
        for b in 0..g.len() {
            if let Some(path) = g.shortest_path(0, b) {
                let walked: f64 = path.windows(2).map(|w| g.distance(w[0], w[1])).sum();
                assert!((walked - g.distance(0, b)).abs() < 1e-9, "{scan}: 0 -> {b}");
            }
        }
    }
}

#[test]
fn vendored_matterport_graphs_are_undirected_with_consistent_shortest_paths() {
    let dir = vendored_r2r();
    let records = read_annotations(&dir.join("R2R_val_unseen.json")).unwrap();
    let scans: BTreeSet<String> = records.iter().map(|r| r.scan.clone()).collect();
    let scans: Vec<String> = scans.into_iter().collect();
    assert_eq!(scans.len(), 11);
    // Exactly the graphs val_unseen uses are vendored, no more.
    let mut files: Vec<String> = std::fs::read_dir(dir.join("connectivity"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let expected: Vec<String> = scans
        .iter()
        .map(|s| format!("{s}_connectivity.json"))
        .collect();
    assert_eq!(files, expected);
    assert_graphs_consistent(&dir.join("connectivity"), &scans);
}

#[test]
fn every_full_matterport_graph_is_undirected_with_consistent_shortest_paths() {
    let Some(dir) =
        full_r2r("every_full_matterport_graph_is_undirected_with_consistent_shortest_paths")
    else {
        return;
    };
    let dir = dir.join("connectivity");
    let scans: Vec<String> = std::fs::read_to_string(dir.join("scans.txt"))
        .unwrap()
        .split_whitespace()
        .map(String::from)
        .collect();
    assert_eq!(scans.len(), 90);
    assert_graphs_consistent(&dir, &scans);
}
