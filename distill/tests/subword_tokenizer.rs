//! Subword tokenisers against Python's `tokenizers` (issue 18): the first 200 instructions of
//! the vendored val_unseen encode to the ids `fixtures/make_tokenizer.py` stored, for a
//! `tokenizer.json` and for a BERT `vocab.txt`, and a dataset read with the tokenizer carries
//! them (cut to its 80 tokens as the Python tokenizer's truncation cuts).

use std::collections::HashMap;
use std::path::PathBuf;

#[path = "common/stages.rs"]
mod stages;

use icod_distill::env::{Dataset, Subwords, TextTokenizer};
use icod_distill::model::AgentConfig;
use icod_distill::train::checkpoint::{load_model, read_tensors, META_VOCAB};
use icod_distill::train::s1::StageSettings;
use icod_distill::train::MemoryReporter;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tokenizer")
}

fn val_unseen_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/r2r-val-unseen")
}

struct Row {
    instr_id: String,
    tokenizer_json: Vec<u32>,
    vocab_txt: Vec<u32>,
    truncated_80: Vec<u32>,
}

fn rows() -> Vec<Row> {
    let text = std::fs::read_to_string(fixtures().join("ids.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let ids = |r: &serde_json::Value, k: &str| -> Vec<u32> {
        r[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as u32)
            .collect()
    };
    let rows: Vec<Row> = v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| Row {
            instr_id: r["instr_id"].as_str().unwrap().to_string(),
            tokenizer_json: ids(r, "tokenizer_json"),
            vocab_txt: ids(r, "vocab_txt"),
            truncated_80: ids(r, "truncated_80"),
        })
        .collect();
    assert_eq!(rows.len(), 200);
    rows
}

/// The instructions of the vendored val_unseen by icod's episode id.
fn instructions() -> HashMap<String, String> {
    let text = std::fs::read_to_string(val_unseen_dir().join("R2R_val_unseen.json")).unwrap();
    let records: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut out = HashMap::new();
    for r in records.as_array().unwrap() {
        for (j, t) in r["instructions"].as_array().unwrap().iter().enumerate() {
            out.insert(
                format!("{}_{j}", r["path_id"]),
                t.as_str().unwrap().to_string(),
            );
        }
    }
    out
}

#[test]
fn a_tokenizer_json_and_a_vocab_txt_encode_as_python_does() {
    let texts = instructions();
    let json = Subwords::load(&fixtures().join("tokenizer.json")).unwrap();
    let vocab = Subwords::load(&fixtures().join("vocab.txt")).unwrap();
    assert_eq!((json.vocab_size(), vocab.vocab_size()), (800, 800));
    let mut cut = 0;
    for row in rows() {
        let text = &texts[&row.instr_id];
        assert_eq!(
            json.encode(text, usize::MAX).unwrap(),
            row.tokenizer_json,
            "{text}"
        );
        assert_eq!(
            vocab.encode(text, usize::MAX).unwrap(),
            row.vocab_txt,
            "{text}"
        );
        assert_eq!(json.encode(text, 80).unwrap(), row.truncated_80, "{text}");
        cut += usize::from(row.truncated_80 != row.tokenizer_json);
    }
    assert!(cut > 0, "some instructions are longer than 80 tokens");
}

#[test]
fn a_dataset_read_with_a_tokenizer_carries_its_ids_and_a_checkpoint_s_record_round_trips() {
    let tokenizer = fixtures().join("tokenizer.json");
    let ds = Dataset::load_with_tokenizer(&val_unseen_dir(), Some(&tokenizer)).unwrap();
    let words = Dataset::load(&val_unseen_dir()).unwrap();
    assert_ne!(
        ds.fingerprint(),
        words.fingerprint(),
        "other ids, another dataset"
    );
    assert_eq!(ds.vocab_size(), 800);
    let episodes: HashMap<&str, &Vec<u32>> = ds
        .split("val_unseen")
        .unwrap()
        .iter()
        .map(|e| (e.instr_id.as_str(), &e.tokens))
        .collect();
    for row in rows() {
        assert_eq!(episodes[row.instr_id.as_str()], &row.truncated_80);
    }
    // What a checkpoint records reads back as the same tokenizer, encoding the same.
    let record = ds.vocab().to_json();
    let back = TextTokenizer::from_json(&record).unwrap();
    assert_eq!(&back, ds.vocab());
    let text = "Walk past the couch and stop at the 3rd door.";
    assert_eq!(back.encode(text, 80), ds.vocab().encode(text, 80));

    // A model is evaluated with the tokenizer it learned with; a mismatch is refused.
    let same = ds.clone().for_model(Some(&record)).unwrap();
    assert_eq!(
        same.split("val_unseen").unwrap()[0].tokens,
        ds.split("val_unseen").unwrap()[0].tokens
    );
    let e = ds
        .clone()
        .for_model(Some(&words.vocab().to_json()))
        .unwrap_err();
    assert!(
        e.contains("word vocabulary") && e.contains("subword tokenizer"),
        "{e}"
    );
    let other =
        Dataset::load_with_tokenizer(&val_unseen_dir(), Some(&fixtures().join("vocab.txt")))
            .unwrap();
    let e = other.for_model(Some(&record)).unwrap_err();
    assert!(e.contains("sha256"), "{e}");
    // A plain-text dataset is re-encoded with the model's own tokenizer.
    let reencoded = words.for_model(Some(&record)).unwrap();
    assert_eq!(
        reencoded.split("val_unseen").unwrap()[0].tokens,
        ds.split("val_unseen").unwrap()[0].tokens
    );
}

#[test]
fn a_broken_tokenizer_file_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    for (name, content) in [
        ("tokenizer.json", "{\"not\": \"a tokenizer\"}"),
        ("cut.json", "{\"version\": \"1.0\", \"model\": {"),
        ("vocab.txt", "hello\nworld\n"),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, content).unwrap();
        let e = Subwords::load(&path).unwrap_err().to_string();
        assert!(e.contains(&path.display().to_string()), "{name}: {e}");
    }
    let e = Subwords::load(&dir.path().join("absent.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no such tokenizer file"), "{e}");
}

#[test]
fn a_model_trained_with_a_subword_tokenizer_records_it_in_its_checkpoint() {
    let tiny = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny");
    let ds = Dataset::load_with_tokenizer(&tiny, Some(&fixtures().join("tokenizer.json"))).unwrap();
    let cfg = AgentConfig::preset("tiny-s")
        .unwrap()
        .with_vocab(ds.vocab_size())
        .with_feat_dim(ds.features().unwrap().dim());
    assert_eq!(
        cfg.vocab_size, 800,
        "the embedding covers the tokenizer's ids"
    );
    let tmp = tempfile::tempdir().unwrap();
    let settings = StageSettings {
        iterations: 1,
        batch_size: 2,
        eval_every: 1,
        ..StageSettings::default()
    };
    let mut rep = MemoryReporter::default();
    let out = stages::s1("L", &cfg, &settings, &ds, tmp.path(), false, &mut rep).unwrap();
    let (_, meta) = read_tensors(&out.output).unwrap();
    assert_eq!(meta[META_VOCAB], ds.vocab().to_json());
    let model = load_model(&out.output).unwrap();
    let back = ds.for_model(model.vocab_json.as_deref()).unwrap();
    assert!(matches!(back.vocab(), TextTokenizer::Subwords(_)));
}
