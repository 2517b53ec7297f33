use std::collections::HashMap;

use candle::Device;

use super::*;
use crate::model::Agent;
use crate::train::checkpoint::{save_model, write_tensors};

/// The tokenizer record the saved models carry.
const WORDS: Option<&str> = Some("{\"words\":[]}");

fn config() -> AgentConfig {
    let mut cfg = AgentConfig::preset("tiny-s").unwrap();
    cfg.vocab_size = 20;
    cfg.feat_dim = 16;
    cfg
}

/// Every variable's values, by name.
fn values(varmap: &VarMap) -> HashMap<String, Vec<f32>> {
    let data = varmap.data().lock().unwrap();
    data.iter()
        .map(|(k, v)| {
            let flat = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            (k.clone(), flat)
        })
        .collect()
}

/// A model of `config()` from `seed`, saved to `dir/name`.
fn saved(dir: &Path, name: &str, seed: u64) -> (PathBuf, HashMap<String, Vec<f32>>) {
    let (_, varmap) = Agent::build(&config(), seed, &Device::Cpu).unwrap();
    let path = dir.join(name);
    save_model(&path, &varmap, &config(), WORDS).unwrap();
    (path, values(&varmap))
}

/// The tensors of `path` with `edit` applied, written to `dir/name` without icod metadata.
fn rewritten(
    dir: &Path,
    from: &Path,
    name: &str,
    edit: impl Fn(&mut Vec<(String, Tensor)>),
) -> PathBuf {
    let (tensors, _) = read_tensors(from).unwrap();
    let mut tensors: Vec<(String, Tensor)> = tensors.into_iter().collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    edit(&mut tensors);
    let path = dir.join(name);
    write_tensors(&path, &tensors, HashMap::new()).unwrap();
    path
}

fn strict(path: &Path) -> WeightsFile {
    WeightsFile {
        path: path.to_path_buf(),
        strict: true,
        renames: Vec::new(),
    }
}

#[test]
fn a_model_starts_from_every_variable_of_an_icod_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (path, expected) = saved(dir.path(), "l.safetensors", 1);
    let (_, varmap) = Agent::build(&config(), 2, &Device::Cpu).unwrap();
    assert_ne!(values(&varmap), expected, "another seed starts elsewhere");
    let report = load_initial_weights(&varmap, &config(), WORDS, &strict(&path)).unwrap();
    assert_eq!(values(&varmap), expected);
    assert_eq!(report.mapped, expected.len());
    assert!(
        report.missing.is_empty() && report.unused.is_empty(),
        "{report}"
    );
}

#[test]
fn strict_refuses_weights_missing_one_tensor_by_its_name_and_sets_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = saved(dir.path(), "l.safetensors", 1);
    let dropped = "global.dist_bias.weight";
    let partial = rewritten(dir.path(), &path, "partial.safetensors", |t| {
        let before = t.len();
        t.retain(|(k, _)| k != dropped);
        assert_eq!(t.len() + 1, before, "the test drops a real variable");
    });
    let (_, varmap) = Agent::build(&config(), 2, &Device::Cpu).unwrap();
    let seeded = values(&varmap);
    let e = load_initial_weights(&varmap, &config(), WORDS, &strict(&partial)).unwrap_err();
    let message = e.to_string();
    assert!(
        matches!(&e, InitError::Unmapped { missing, .. } if missing == &[dropped.to_string()]),
        "{message}"
    );
    assert!(
        message.contains(dropped) && message.contains("init_strict"),
        "{message}"
    );
    assert_eq!(values(&varmap), seeded, "a refused file changes nothing");

    // Not strict: the rest is set, the missing one keeps its seeded value and is listed.
    let lenient = WeightsFile {
        path: partial,
        strict: false,
        renames: Vec::new(),
    };
    let report = load_initial_weights(&varmap, &config(), WORDS, &lenient).unwrap();
    assert_eq!(report.missing, [dropped]);
    assert_eq!(report.mapped, seeded.len() - 1);
    assert_eq!(values(&varmap)[dropped], seeded[dropped]);
}

#[test]
fn a_wrong_shape_names_the_tensor_and_both_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = saved(dir.path(), "l.safetensors", 1);
    let name = "global.dist_bias.weight";
    let bad = rewritten(dir.path(), &path, "bad.safetensors", |t| {
        let entry = t.iter_mut().find(|(k, _)| k == name).unwrap();
        entry.1 = Tensor::zeros((3, 5), candle::DType::F32, &Device::Cpu).unwrap();
    });
    let (_, varmap) = Agent::build(&config(), 2, &Device::Cpu).unwrap();
    let model_shape = varmap.data().lock().unwrap()[name].dims().to_vec();
    let e = load_initial_weights(&varmap, &config(), WORDS, &strict(&bad)).unwrap_err();
    assert_eq!(
        e.to_string(),
        format!(
            "{}: tensor {name} has shape [3, 5] in the weights, {model_shape:?} in the model",
            bad.display()
        )
    );
}

#[test]
fn a_truncated_or_foreign_file_is_an_error_naming_it_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = saved(dir.path(), "l.safetensors", 1);
    let bytes = std::fs::read(&path).unwrap();
    let (_, varmap) = Agent::build(&config(), 2, &Device::Cpu).unwrap();
    for (name, content) in [
        ("truncated.safetensors", bytes[..bytes.len() / 2].to_vec()),
        ("header-only.safetensors", bytes[..6].to_vec()),
        ("empty.safetensors", Vec::new()),
        ("text.safetensors", b"{\"not\": \"weights\"}".to_vec()),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, content).unwrap();
        let e = load_initial_weights(&varmap, &config(), WORDS, &strict(&p)).unwrap_err();
        assert!(matches!(e, InitError::Unreadable { .. }), "{name}: {e}");
        assert!(e.to_string().starts_with(&p.display().to_string()), "{e}");
    }
    let missing = dir.path().join("absent.safetensors");
    let e = load_initial_weights(&varmap, &config(), WORDS, &strict(&missing)).unwrap_err();
    assert!(matches!(e, InitError::Unreadable { .. }), "{e}");
    // A PyTorch pickle of the legacy format is recognised, and refused as not implemented.
    let pt = dir.path().join("teacher.pt");
    std::fs::write(&pt, [0x80u8, 0x02, b'c']).unwrap();
    let e = load_initial_weights(&varmap, &config(), WORDS, &strict(&pt)).unwrap_err();
    assert!(matches!(e, InitError::NotImplemented { .. }), "{e}");
}

#[test]
fn a_config_or_vocabulary_no_shape_shows_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = saved(dir.path(), "l.safetensors", 1);
    let mut other = config();
    other.heads = 2;
    let (_, varmap) = Agent::build(&other, 2, &Device::Cpu).unwrap();
    let e = load_initial_weights(&varmap, &other, WORDS, &strict(&path)).unwrap_err();
    assert!(matches!(e, InitError::Config { field: "heads", .. }), "{e}");
    let (_, varmap) = Agent::build(&config(), 2, &Device::Cpu).unwrap();
    let e = load_initial_weights(
        &varmap,
        &config(),
        Some("{\"words\":[\"go\"]}"),
        &strict(&path),
    )
    .unwrap_err();
    assert!(matches!(e, InitError::Vocabulary { .. }), "{e}");
}
