//! A PyTorch teacher with DUET/GOAT module names (issue 18): `fixtures/make_torch_teacher.py`
//! saved it with `torch.save` and computed one decision step in PyTorch with an independent
//! forward; loaded here through the name map, icod's agent gives the same logits. The export
//! (icod's variables under DUET's names) reads back to the same logits, and what cannot start a
//! model is refused, naming it.

use std::path::{Path, PathBuf};

use candle::{DType, Device, Tensor};
use icod_distill::model::{Activation, Agent, AgentConfig, GraphInput, PanoInput};
use icod_distill::train::checkpoint::{sorted_vars, write_tensors};
use icod_distill::train::init_weights::{load_initial_weights, InitError, WeightsFile};
use icod_distill::train::torch_file::read_state_dict;
use icod_distill::train::torch_names::from_icod;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torch_teacher")
}

fn step_json() -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixtures().join("step.json")).unwrap()).unwrap()
}

fn config(step: &Value) -> AgentConfig {
    let c = &step["config"];
    let n = |k: &str| c[k].as_u64().unwrap() as usize;
    AgentConfig {
        vocab_size: n("vocab_size"),
        hidden: n("hidden"),
        heads: n("heads"),
        intermediate: n("intermediate"),
        text_layers: n("text_layers"),
        pano_layers: n("pano_layers"),
        cross_layers: n("cross_layers"),
        feat_dim: n("feat_dim"),
        angle_dim: n("angle_dim"),
        max_text_len: n("max_text_len"),
        max_steps: n("max_steps"),
        dropout: 0.1,
        attn_dropout: 0.1,
        feat_dropout: 0.0,
        layer_norm_eps: 1e-12,
        init_std: 0.02,
        activation: Activation::Gelu,
    }
}

/// A nested JSON array as a flat f64 list and its shape.
fn flat(v: &Value) -> (Vec<f64>, Vec<usize>) {
    match v {
        Value::Array(items) => {
            let parts: Vec<_> = items.iter().map(flat).collect();
            let mut shape = vec![items.len()];
            shape.extend(parts.first().map_or(vec![], |p| p.1.clone()));
            (parts.into_iter().flat_map(|p| p.0).collect(), shape)
        }
        Value::Number(n) => (vec![n.as_f64().unwrap()], vec![]),
        other => panic!("not a number: {other}"),
    }
}

fn tensor(step: &Value, key: &str, dtype: DType) -> Tensor {
    let (values, shape) = flat(&step["inputs"][key]);
    Tensor::new(values, &Device::Cpu)
        .unwrap()
        .reshape(shape)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// One decision step on the fixture's inputs, in evaluation mode: logits and [MEM].
fn step_of(agent: &Agent, step: &Value) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let text = agent
        .encode_text(
            &tensor(step, "tokens", DType::U32),
            &tensor(step, "text_mask", DType::U8),
            false,
            &mut rng,
        )
        .unwrap();
    let pano = agent
        .encode_panorama(
            &PanoInput {
                feats: tensor(step, "feats", DType::F32),
                angles: tensor(step, "angles", DType::F32),
                mask: tensor(step, "view_mask", DType::U8),
            },
            false,
            &mut rng,
        )
        .unwrap();
    let graph = GraphInput {
        view_to_node: tensor(step, "view_to_node", DType::I64),
        node_embeds: tensor(step, "node_embeds", DType::F32),
        node_mask: tensor(step, "node_mask", DType::U8),
        node_visited: tensor(step, "node_visited", DType::U8),
        node_steps: tensor(step, "node_steps", DType::U32),
        node_dist: tensor(step, "node_dist", DType::F32),
        mem: tensor(step, "mem", DType::F32),
    };
    let out = agent.step(&text, &pano, &graph, false, &mut rng).unwrap();
    let logits = out.logits.flatten_all().unwrap().to_vec1().unwrap();
    let mem = out.new_mem.flatten_all().unwrap().to_vec1().unwrap();
    (logits, mem)
}

fn assert_close(got: &[f32], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (*g as f64 - w).abs() <= 1e-5,
            "{what}[{i}]: icod {g}, PyTorch {w}"
        );
    }
}

type Loaded = (Agent, icod_distill::train::init_weights::InitReport);

fn load(path: &Path, cfg: &AgentConfig, strict: bool) -> Result<Loaded, InitError> {
    load_renamed(path, cfg, strict, Vec::new())
}

fn load_renamed(
    path: &Path,
    cfg: &AgentConfig,
    strict: bool,
    renames: Vec<(String, String)>,
) -> Result<Loaded, InitError> {
    let (agent, varmap) = Agent::build(cfg, 7, &Device::Cpu).unwrap();
    let weights = WeightsFile {
        path: path.to_path_buf(),
        strict,
        renames,
    };
    let report = load_initial_weights(&varmap, cfg, None, &weights)?;
    Ok((agent, report))
}

#[test]
fn a_duet_named_pytorch_teacher_decides_as_pytorch_computed() {
    let step = step_json();
    let cfg = config(&step);
    // DUET's nesting, found without being told.
    let dict = read_state_dict(&fixtures().join("teacher.pt")).unwrap();
    assert_eq!(dict.keys, ["vln_bert", "state_dict"]);
    assert_eq!(dict.tensors.len(), 127);
    assert!(dict.tensors.iter().all(|(k, _)| k.starts_with("vln_bert.")));
    let (agent, report) = load(&fixtures().join("teacher.pt"), &cfg, true).unwrap();
    assert!(report.missing.is_empty(), "{report}");
    // What DUET has and icod does not: the key biases (they cancel in softmax) and the text's
    // token types.
    assert!(
        report
            .unused
            .iter()
            .all(|n| n.ends_with("key.bias")
                || n == "vln_bert.embeddings.token_type_embeddings.weight"),
        "{report}"
    );
    assert_eq!(report.unused.len(), 1 + 2 * 2 + 1, "{report}");
    let (logits, mem) = step_of(&agent, &step);
    assert_close(&logits, &flat(&step["logits"]).0, "logits");
    assert_close(&mem, &flat(&step["new_mem"]).0, "new_mem");
    // A model from its seed decides otherwise: the weights did the work.
    let (seeded, _) = Agent::build(&cfg, 7, &Device::Cpu).unwrap();
    assert_ne!(step_of(&seeded, &step).0, logits);
}

#[test]
fn the_export_under_duet_names_reads_back_to_the_same_logits_and_strictness_names_a_gap() {
    let step = step_json();
    let cfg = config(&step);
    let (agent, varmap) = Agent::build(&cfg, 3, &Device::Cpu).unwrap();
    let vars = sorted_vars(&varmap);
    let exported = from_icod(&vars).unwrap();
    let names: Vec<&str> = exported.iter().map(|(k, _)| k.as_str()).collect();
    assert!(names.contains(&"img_embeddings.pano_encoder.layers.0.self_attn.in_proj_weight"));
    assert!(names.contains(&"local_encoder.encoder.x_layers.0.visn_self_att.self.key.bias"));
    assert!(names.iter().all(|n| !n.starts_with("text.")), "{names:?}");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("student.safetensors");
    write_tensors(&file, &exported, Default::default()).unwrap();
    let (back, report) = load(&file, &cfg, true).unwrap();
    assert!(report.missing.is_empty(), "{report}");
    assert_eq!(step_of(&back, &step), step_of(&agent, &step));
    // For the check in PyTorch that CI cannot run (no torch there):
    // `ICOD_EXPORT_CHECK=DIR cargo test …`, then `make_torch_teacher.py --check DIR/student.safetensors`.
    if let Some(out) = std::env::var_os("ICOD_EXPORT_CHECK") {
        let out = PathBuf::from(out);
        std::fs::copy(&file, out.join("student.safetensors")).unwrap();
        let logits = step_of(&agent, &step).0;
        let rows: Vec<&[f32]> = logits.chunks(logits.len() / 2).collect();
        std::fs::write(
            out.join("student.safetensors.logits.json"),
            serde_json::to_string(&rows).unwrap(),
        )
        .unwrap();
    }

    // A checkpoint whose modules are named otherwise loads with the spec's own renames.
    let other: Vec<_> = exported
        .iter()
        .map(|(k, t)| {
            (
                k.replace("lang_encoder.layer.", "bert.encoder.layer."),
                t.clone(),
            )
        })
        .collect();
    let file = dir.path().join("renamed.safetensors");
    write_tensors(&file, &other, Default::default()).unwrap();
    let e = load(&file, &cfg, true).unwrap_err();
    assert!(e.to_string().contains("text.encoder.layer.0"), "{e}");
    let renames = vec![(
        "bert.encoder.layer.".to_string(),
        "lang_encoder.layer.".to_string(),
    )];
    let (renamed, report) = load_renamed(&file, &cfg, true, renames).unwrap();
    assert!(report.missing.is_empty(), "{report}");
    assert!(
        report.unused.iter().all(|n| n.ends_with(".key.bias")),
        "only the zero key biases: {report}"
    );
    assert_eq!(step_of(&renamed, &step), step_of(&agent, &step));

    // One tensor fewer: strict refuses, naming icod's variable; lenient lists it.
    let dropped = "global_encoder.sprel_heads.weight";
    let partial: Vec<_> = exported.into_iter().filter(|(k, _)| k != dropped).collect();
    let file = dir.path().join("partial.safetensors");
    write_tensors(&file, &partial, Default::default()).unwrap();
    let e = load(&file, &cfg, true).unwrap_err();
    assert!(e.to_string().contains("global.dist_bias.weight"), "{e}");
    let (_, report) = load(&file, &cfg, false).unwrap();
    assert_eq!(report.missing, ["global.dist_bias.weight"]);
}

#[test]
fn a_cut_or_foreign_pytorch_file_is_an_error_naming_it() {
    let cfg = config(&step_json());
    let bytes = std::fs::read(fixtures().join("teacher.pt")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (name, content) in [
        ("cut.pt", bytes[..bytes.len() / 2].to_vec()),
        ("head.pt", bytes[..64].to_vec()),
        ("zip.pt", b"PK\x03\x04 not really a zip".to_vec()),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, content).unwrap();
        let e = load(&path, &cfg, true).unwrap_err();
        assert!(matches!(e, InitError::Unreadable { .. }), "{name}: {e}");
        assert!(
            e.to_string().starts_with(&path.display().to_string()),
            "{e}"
        );
    }
    let legacy = dir.path().join("legacy.pt");
    std::fs::write(&legacy, [0x80, 0x02, b'c']).unwrap();
    let e = load(&legacy, &cfg, true).unwrap_err();
    assert!(matches!(e, InitError::NotImplemented { .. }), "{e}");
    // Another architecture: a shape that differs names the tensor and both shapes.
    let mut wide = cfg.clone();
    wide.intermediate = 48;
    let e = load(&fixtures().join("teacher.pt"), &wide, true).unwrap_err();
    assert!(matches!(e, InitError::Shape { .. }), "{e}");
    let e = e.to_string();
    assert!(
        e.contains(
            "tensor global.encoder.layer.0.intermediate.dense.bias \
             (vln_bert.global_encoder.encoder.x_layers.0.visn_inter.dense.bias in the file) \
             has shape [32] in the weights, [48] in the model"
        ),
        "{e}"
    );
}
