//! An R2R-format dataset on disk, loaded and checked once.
//!
//! Layout (the real R2R release and the synthetic generator both fit it):
//! ```text
//! DIR/R2R_{split}.json                 annotations, one file per split
//! DIR/connectivity/{scan}_connectivity.json
//! DIR/features/*.hdf5 | *.safetensors  optional, keys {scan}_{viewpoint}, shape (36, D)
//! DIR/vocab.json                       optional; otherwise built from the train split
//! ```
//! Loading validates everything an episode will touch — every path viewpoint is in its scan's
//! graph, every node of a used scan has features — so a training run cannot die an hour in on
//! a missing key. Only the scans the annotations use are read.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::error::{EnvError, Result};
use super::features::FeatureStore;
use super::graph::NavGraph;
use super::subwords::Subwords;
use super::text_tokenizer::TextTokenizer;
use super::tokenizer::{split_words, Vocab};

/// Splits in the order they are reported.
pub const STANDARD_SPLITS: [&str; 3] = ["train", "val_seen", "val_unseen"];

/// Instructions longer than this are truncated (R2R instructions average ~29 words).
pub const MAX_INSTRUCTION_TOKENS: usize = 80;

/// One entry of an R2R annotation file: a path with its instructions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PathRecord {
    pub path_id: i64,
    pub scan: String,
    pub path: Vec<String>,
    pub heading: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance: Option<f64>,
    pub instructions: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instr_encodings: Option<Vec<Vec<i64>>>,
}

/// One instruction to follow: R2R counts each instruction of a path as its own episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `"{path_id}_{j}"` for the j-th instruction of the path.
    pub instr_id: String,
    pub path_id: i64,
    pub scan: String,
    /// The reference path, start first, goal last.
    pub path: Vec<String>,
    /// Initial heading at the start, radians.
    pub heading: f64,
    pub instruction: String,
    /// Token ids: the dataset's `instr_encodings` when present, otherwise the word vocabulary's.
    pub tokens: Vec<u32>,
}

impl Episode {
    pub fn start(&self) -> &str {
        &self.path[0]
    }

    pub fn goal(&self) -> &str {
        self.path.last().expect("paths are non-empty")
    }
}

/// Reads an annotation file; JSON errors carry their line and column.
pub fn read_annotations(path: &Path) -> Result<Vec<PathRecord>> {
    let text = std::fs::read_to_string(path).map_err(|e| EnvError::io(path, e))?;
    let records: Vec<PathRecord> =
        serde_json::from_str(&text).map_err(|e| EnvError::json(path, e))?;
    let mut seen = BTreeSet::new();
    for r in &records {
        if r.path.is_empty() {
            return Err(EnvError::invalid(
                path,
                format!("path {} is empty", r.path_id),
            ));
        }
        if r.instructions.is_empty() {
            return Err(EnvError::invalid(
                path,
                format!("path {} has no instructions", r.path_id),
            ));
        }
        if let Some(enc) = &r.instr_encodings {
            if enc.len() != r.instructions.len() {
                return Err(EnvError::invalid(
                    path,
                    format!(
                        "path {}: {} instr_encodings for {} instructions",
                        r.path_id,
                        enc.len(),
                        r.instructions.len()
                    ),
                ));
            }
            if enc.iter().flatten().any(|&t| t < 0 || t > u32::MAX as i64) {
                return Err(EnvError::invalid(
                    path,
                    format!("path {}: instr_encodings hold a negative id", r.path_id),
                ));
            }
        }
        if !seen.insert(r.path_id) {
            return Err(EnvError::invalid(
                path,
                format!("path_id {} appears twice", r.path_id),
            ));
        }
    }
    Ok(records)
}

/// The navigation graphs of a set of scans, each loaded once and shared.
pub fn load_graphs<'a>(
    connectivity_dir: &Path,
    scans: impl IntoIterator<Item = &'a str>,
) -> Result<BTreeMap<String, Arc<NavGraph>>> {
    let mut graphs = BTreeMap::new();
    for scan in scans {
        if graphs.contains_key(scan) {
            continue;
        }
        let file = connectivity_file(connectivity_dir, scan);
        graphs.insert(scan.to_string(), Arc::new(NavGraph::load(&file, scan)?));
    }
    Ok(graphs)
}

/// `{dir}/{scan}_connectivity.json`.
pub fn connectivity_file(dir: &Path, scan: &str) -> PathBuf {
    dir.join(format!("{scan}_connectivity.json"))
}

/// A loaded, validated dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    graphs: BTreeMap<String, Arc<NavGraph>>,
    records: BTreeMap<String, Vec<PathRecord>>,
    splits: BTreeMap<String, Vec<Episode>>,
    features: Option<FeatureStore>,
    vocab: TextTokenizer,
    uses_encodings: bool,
    fingerprint: String,
}

impl Dataset {
    /// Loads and validates the dataset at `root` (see the module docs for the layout).
    pub fn load(root: &Path) -> Result<Self> {
        Self::load_with_tokenizer(root, None)
    }

    /// [`Dataset::load`], encoding instructions with the subword tokenizer at `tokenizer` (a
    /// `tokenizer.json` or a BERT `vocab.txt`) instead of the word vocabulary. The file counts
    /// in the fingerprint: other ids, another dataset. Annotations that carry
    /// `instr_encodings` use those as given, so a tokenizer beside them is refused.
    pub fn load_with_tokenizer(root: &Path, tokenizer: Option<&Path>) -> Result<Self> {
        let mut hashed_files: Vec<PathBuf> = Vec::new();
        let mut records = BTreeMap::new();
        for (split, file) in annotation_files(root)? {
            let recs = read_annotations(&file)?;
            hashed_files.push(file);
            records.insert(split, recs);
        }
        if records.is_empty() {
            return Err(EnvError::invalid(
                root,
                "no annotation files (R2R_{split}.json) in this directory",
            ));
        }

        // Graphs of the scans in use, validating every reference path against them.
        let conn_dir = root.join("connectivity");
        let mut graphs = BTreeMap::new();
        for (split, recs) in &records {
            let file = root.join(format!("R2R_{split}.json"));
            for r in recs {
                if !graphs.contains_key(&r.scan) {
                    let conn = connectivity_file(&conn_dir, &r.scan);
                    if !conn.is_file() {
                        return Err(EnvError::UnknownScan {
                            path: file,
                            path_id: r.path_id,
                            scan: r.scan.clone(),
                        });
                    }
                    graphs.insert(r.scan.clone(), Arc::new(NavGraph::load(&conn, &r.scan)?));
                    hashed_files.push(conn);
                }
                let graph = &graphs[&r.scan];
                if let Some(vp) = r.path.iter().find(|vp| graph.node(vp).is_none()) {
                    return Err(EnvError::UnknownViewpoint {
                        path: file,
                        path_id: r.path_id,
                        scan: r.scan.clone(),
                        viewpoint: vp.clone(),
                    });
                }
            }
        }

        let features = FeatureStore::load_dir(&root.join("features"))?;
        if let Some(store) = &features {
            hashed_files.extend(store.files().iter().cloned());
            for (scan, graph) in &graphs {
                for vp in graph.viewpoints() {
                    store.require(scan, &vp.id)?;
                }
            }
        }

        let uses_encodings = records
            .values()
            .flatten()
            .all(|r| r.instr_encodings.is_some());
        let vocab_file = root.join("vocab.json");
        let vocab = match tokenizer {
            Some(file) if uses_encodings => {
                return Err(EnvError::invalid(
                    file,
                    "the annotations carry instr_encodings, which are used as given: \
                     a tokenizer beside them would go unused (remove it from the spec)",
                ))
            }
            Some(file) => {
                hashed_files.push(file.to_path_buf());
                TextTokenizer::Subwords(Box::new(Subwords::load(file)?))
            }
            None if vocab_file.is_file() => {
                hashed_files.push(vocab_file.clone());
                Vocab::load(&vocab_file)?.into()
            }
            None => {
                let train = records.get("train").map(Vec::as_slice).unwrap_or(&[]);
                Vocab::build(
                    train
                        .iter()
                        .flat_map(|r| r.instructions.iter().map(String::as_str)),
                    1,
                )
                .into()
            }
        };
        let splits = records
            .iter()
            .map(|(name, recs)| Ok((name.clone(), episodes(recs, &vocab, uses_encodings)?)))
            .collect::<Result<_>>()?;
        let fingerprint = fingerprint(root, &hashed_files)?;
        Ok(Dataset {
            root: root.to_path_buf(),
            graphs,
            records,
            splits,
            features,
            vocab,
            uses_encodings,
            fingerprint,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// sha256 over the relative names and contents of every file read, in a fixed order.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    pub fn graphs(&self) -> &BTreeMap<String, Arc<NavGraph>> {
        &self.graphs
    }

    pub fn graph(&self, scan: &str) -> Option<&Arc<NavGraph>> {
        self.graphs.get(scan)
    }

    pub fn features(&self) -> Option<&FeatureStore> {
        self.features.as_ref()
    }

    pub fn vocab(&self) -> &TextTokenizer {
        &self.vocab
    }

    /// What a checkpoint of a model trained on this dataset records as its tokenizer
    /// ([`TextTokenizer::to_json`]); `None` when the ids are the annotations' `instr_encodings`.
    pub fn tokenizer_record(&self) -> Option<String> {
        (!self.uses_encodings).then(|| self.vocab.to_json())
    }

    /// Whether token ids come from the annotations' `instr_encodings` rather than [`Vocab`].
    pub fn uses_encodings(&self) -> bool {
        self.uses_encodings
    }

    /// Re-encodes every instruction with another tokenizer — the one a checkpoint was trained
    /// with — so a model reads instructions with the ids it learned. Datasets that ship
    /// `instr_encodings` keep them.
    pub fn with_tokenizer(mut self, tokenizer: TextTokenizer) -> Result<Self> {
        if !self.uses_encodings {
            self.splits = self
                .records
                .iter()
                .map(|(name, recs)| Ok((name.clone(), episodes(recs, &tokenizer, false)?)))
                .collect::<Result<_>>()?;
            self.vocab = tokenizer;
        }
        Ok(self)
    }

    /// The dataset as a model whose checkpoint recorded `recorded` (its tokenizer,
    /// [`TextTokenizer::to_json`]) must read it: re-encoded with that tokenizer when the
    /// dataset is plain text without one of its own, as it is when it names the same one.
    /// Refused, saying which is which, when the ids would mean other tokens: the dataset names
    /// another subword tokenizer, or gives `instr_encodings` to a model that learned with a
    /// tokenizer. A checkpoint that recorded none (trained on `instr_encodings`) takes the
    /// dataset as it is.
    pub fn for_model(self, recorded: Option<&str>) -> std::result::Result<Self, String> {
        let Some(recorded) = recorded else {
            return Ok(self);
        };
        let theirs = TextTokenizer::from_json(recorded)
            .map_err(|e| format!("the tokenizer in the checkpoint's metadata: {e}"))?;
        if self.uses_encodings {
            return Err(format!(
                "the model learned with {}, but this dataset's ids are its instr_encodings",
                theirs.describe()
            ));
        }
        if let (TextTokenizer::Subwords(_), false) = (&self.vocab, self.vocab == theirs) {
            return Err(format!(
                "the model learned with {}, but the dataset names {}",
                theirs.describe(),
                self.vocab.describe()
            ));
        }
        self.with_tokenizer(theirs).map_err(|e| e.to_string())
    }

    /// The size of the token id space the model's embedding must cover.
    pub fn vocab_size(&self) -> usize {
        if self.uses_encodings {
            let max = self
                .splits
                .values()
                .flatten()
                .flat_map(|e| e.tokens.iter())
                .max();
            max.map_or(0, |&m| m as usize + 1)
        } else {
            self.vocab.len()
        }
    }

    /// Names of the splits present, standard ones first.
    pub fn split_names(&self) -> Vec<&str> {
        let mut names: Vec<&str> = STANDARD_SPLITS
            .into_iter()
            .filter(|s| self.splits.contains_key(*s))
            .collect();
        names.extend(
            self.splits
                .keys()
                .map(String::as_str)
                .filter(|s| !STANDARD_SPLITS.contains(s)),
        );
        names
    }

    /// The episodes of a split, or an error listing the splits there are.
    pub fn split(&self, name: &str) -> Result<&[Episode]> {
        self.splits.get(name).map(Vec::as_slice).ok_or_else(|| {
            EnvError::invalid(
                &self.root,
                format!(
                    "no split {name:?}; this dataset has {}",
                    self.split_names().join(", ")
                ),
            )
        })
    }

    /// The path records of a split, as read.
    pub fn records(&self, name: &str) -> Result<&[PathRecord]> {
        self.split(name)?;
        Ok(&self.records[name])
    }

    /// Statistics `icod dataset check` prints.
    pub fn stats(&self) -> DatasetStats {
        let splits = self
            .split_names()
            .into_iter()
            .map(|name| {
                let recs = &self.records[name];
                let eps = &self.splits[name];
                let scans: BTreeSet<&str> = recs.iter().map(|r| r.scan.as_str()).collect();
                let (mut metres, mut steps) = (0.0, 0usize);
                for r in recs {
                    let g = &self.graphs[&r.scan];
                    let nodes: Vec<usize> = r.path.iter().filter_map(|v| g.node(v)).collect();
                    metres += nodes
                        .windows(2)
                        .map(|w| g.distance(w[0], w[1]))
                        .sum::<f64>();
                    steps += r.path.len() - 1;
                }
                let words: usize = eps.iter().map(|e| split_words(&e.instruction).len()).sum();
                let n = recs.len().max(1) as f64;
                SplitStats {
                    name: name.to_string(),
                    paths: recs.len(),
                    episodes: eps.len(),
                    scans: scans.len(),
                    mean_path_m: metres / n,
                    mean_path_steps: steps as f64 / n,
                    mean_instruction_words: words as f64 / eps.len().max(1) as f64,
                }
            })
            .collect();
        DatasetStats {
            scans: self.graphs.len(),
            viewpoints: self.graphs.values().map(|g| g.len()).sum(),
            edges: self.graphs.values().map(|g| g.edge_count()).sum(),
            splits,
            vocab_size: self.vocab_size(),
            feature_dim: self.features.as_ref().map(FeatureStore::dim),
            fingerprint: self.fingerprint.clone(),
        }
    }
}

/// What `icod dataset check` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DatasetStats {
    pub scans: usize,
    pub viewpoints: usize,
    pub edges: usize,
    pub splits: Vec<SplitStats>,
    pub vocab_size: usize,
    pub feature_dim: Option<usize>,
    pub fingerprint: String,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SplitStats {
    pub name: String,
    pub paths: usize,
    pub episodes: usize,
    pub scans: usize,
    pub mean_path_m: f64,
    pub mean_path_steps: f64,
    pub mean_instruction_words: f64,
}

/// `R2R_{split}.json` files of a directory, by split name.
fn annotation_files(root: &Path) -> Result<Vec<(String, PathBuf)>> {
    let entries = std::fs::read_dir(root).map_err(|e| EnvError::io(root, e))?;
    let mut out = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| EnvError::io(root, e))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        if let Some(split) = name
            .strip_prefix("R2R_")
            .and_then(|rest| rest.strip_suffix(".json"))
        {
            if !split.is_empty() {
                out.push((split.to_string(), path.clone()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// One episode per instruction, `instr_id = "{path_id}_{j}"`.
pub fn episodes(
    records: &[PathRecord],
    tokenizer: &TextTokenizer,
    use_encodings: bool,
) -> Result<Vec<Episode>> {
    let mut out = Vec::new();
    for r in records {
        for (j, instruction) in r.instructions.iter().enumerate() {
            let tokens = match (&r.instr_encodings, use_encodings) {
                (Some(enc), true) => enc[j].iter().map(|&t| t as u32).collect(),
                _ => tokenizer
                    .encode(instruction, MAX_INSTRUCTION_TOKENS)
                    .map_err(|e| EnvError::Invalid {
                        path: PathBuf::from(format!("path {}", r.path_id)),
                        message: format!("instruction {j} does not tokenize: {e}"),
                    })?,
            };
            out.push(Episode {
                instr_id: format!("{}_{j}", r.path_id),
                path_id: r.path_id,
                scan: r.scan.clone(),
                path: r.path.clone(),
                heading: r.heading,
                instruction: instruction.clone(),
                tokens,
            });
        }
    }
    Ok(out)
}

/// sha256 over (relative path, length, contents) of each file, sorted by relative path, so the
/// same files give the same fingerprint wherever the dataset lives.
fn fingerprint(root: &Path, files: &[PathBuf]) -> Result<String> {
    use std::io::Read;
    let mut named: Vec<(String, &PathBuf)> = files
        .iter()
        .map(|f| {
            let rel = f.strip_prefix(root).unwrap_or(f);
            (rel.to_string_lossy().replace('\\', "/"), f)
        })
        .collect();
    named.sort();
    named.dedup_by(|a, b| a.0 == b.0);
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    for (rel, file) in named {
        let mut f = std::fs::File::open(file).map_err(|e| EnvError::io(file, e))?;
        let len = f.metadata().map_err(|e| EnvError::io(file, e))?.len();
        hasher.update(rel.as_bytes());
        hasher.update([0]);
        hasher.update(len.to_le_bytes());
        loop {
            let n = f.read(&mut buf).map_err(|e| EnvError::io(file, e))?;
            if n == 0 {
                break;
            }
            hasher.update(&buf[..n]);
        }
    }
    Ok(hex::encode(hasher.finalize()))
}
