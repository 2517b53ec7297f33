//! Starting a model from existing weights instead of a random initialisation (issue 18): the
//! paper's L *is* a pre-trained, fine-tuned GOAT that ICoD then distils (Sec. 5.1), and a lab
//! that has such a teacher wants to distil it, not to train another.
//!
//! The model is built from its seed first, then every variable the weights file names is
//! overwritten. What was set, what the file lacks and what it has besides is reported; with
//! `strict` (the spec's `init_strict`, default) a file that leaves any variable unset is
//! refused, naming it, so a renamed module never trains silently from random weights.
//!
//! Read here: icod model checkpoints (any stage's best or last), icod resume checkpoints (their
//! model part), safetensors files, and PyTorch checkpoints (`torch.save`'s zip archive, the
//! state_dict found under the keys DUET and GOAT nest it in, `train::torch_file`). Names that
//! are not icod's go through the DUET/GOAT name map (`train::torch_names`).

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle::{Device, Tensor};
use candle_nn::VarMap;
use icod_api::metric::MetricKey;

use super::checkpoint::{
    read_tensors, CARRIED_PREFIX, FORMAT_RESUME, META_CONFIG, META_FORMAT, META_VOCAB,
};
use super::reporter::MetricPoint;
use super::torch_file::read_state_dict;
use super::torch_names::to_icod;
use crate::env::Dataset;
use crate::model::{Agent, AgentConfig};

/// Where a model's initial weights come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WeightsFile {
    pub path: PathBuf,
    /// Refuse weights that leave a variable of the model unset.
    pub strict: bool,
    /// (file prefix, new prefix) renames tried before the DUET/GOAT map (`init_names`).
    pub renames: Vec<(String, String)>,
}

impl WeightsFile {
    /// The weights `spec` (a model of a chain spec) names, found at `path`.
    pub fn for_spec(path: PathBuf, spec: &icod_api::agent::AgentSpec) -> Self {
        WeightsFile {
            path,
            strict: spec.init_is_strict(),
            renames: spec.init_renames(),
        }
    }
}

/// What loading a weights file did to a model.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct InitReport {
    /// Variables set from the file.
    pub mapped: usize,
    /// Variables the file has no tensor for (left at their seeded values; empty when strict).
    pub missing: Vec<String>,
    /// Tensors of the file that are no variable of the model.
    pub unused: Vec<String>,
}

impl std::fmt::Display for InitReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} variables set, {} missing (left at their seeded values), {} tensors unused",
            self.mapped,
            self.missing.len(),
            self.unused.len()
        )?;
        if !self.missing.is_empty() {
            write!(f, "; missing: {}", list(&self.missing))?;
        }
        if !self.unused.is_empty() {
            write!(f, "; unused: {}", list(&self.unused))?;
        }
        Ok(())
    }
}

/// Why a weights file cannot start a model; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum InitError {
    /// Unreadable, truncated or not a weights file at all.
    #[error("{path}: {message}")]
    Unreadable { path: String, message: String },
    #[error(
        "{path}: init_strict: the weights leave {count} variable(s) of the model unset: {names} \
         (set init_strict = false to start those from the seed)",
        count = .missing.len(), names = list(.missing)
    )]
    Unmapped { path: String, missing: Vec<String> },
    #[error("{path}: tensor {name} has shape {file:?} in the weights, {model:?} in the model")]
    Shape {
        path: String,
        name: String,
        file: Vec<usize>,
        model: Vec<usize>,
    },
    /// The file's own config disagrees with the model's in a way shapes cannot show.
    #[error("{path}: {field} is {file} in the weights' config but {model} in the model's")]
    Config {
        path: String,
        field: &'static str,
        file: String,
        model: String,
    },
    #[error(
        "{path}: the weights were trained with another instruction tokenizer than this \
         dataset's: token ids would mean other words"
    )]
    Vocabulary { path: String },
    #[error("{path}: {what} is not implemented: save it again with a current torch.save, or as safetensors")]
    NotImplemented { path: String, what: &'static str },
}

/// At most this many names in a message; the rest are counted.
const LISTED: usize = 8;

fn list(names: &[String]) -> String {
    let mut s = names
        .iter()
        .take(LISTED)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > LISTED {
        s.push_str(&format!(" and {} more", names.len() - LISTED));
    }
    s
}

/// Sets the variables of `varmap` (a model of `cfg`) from `weights`. `vocab_json` is the
/// tokenizer the model will read instructions with ([`crate::env::TextTokenizer::to_json`]),
/// `None` when the dataset gives `instr_encodings`; an icod checkpoint that recorded another
/// is refused. Nothing is set unless everything checks out.
pub fn load_initial_weights(
    varmap: &VarMap,
    cfg: &AgentConfig,
    vocab_json: Option<&str>,
    weights: &WeightsFile,
) -> Result<InitReport, InitError> {
    let path = &weights.path;
    let shown = path.display().to_string();
    let unreadable = |message: String| InitError::Unreadable {
        path: shown.clone(),
        message,
    };
    let (tensors, meta) = match format_of(path)? {
        Format::TorchZip => {
            let dict = read_state_dict(path).map_err(unreadable)?;
            tracing::info!(path = %path.display(), nested = ?dict.keys, "a PyTorch state_dict");
            (dict.tensors.into_iter().collect(), HashMap::new())
        }
        Format::Safetensors => read_tensors(path).map_err(|e| {
            unreadable(match e {
                super::checkpoint::CheckpointError::Invalid { message, .. } => message,
                other => other.to_string(),
            })
        })?,
    };
    if let Some(file_cfg) = meta.get(META_CONFIG) {
        check_config(&shown, file_cfg, cfg)?;
    }
    // N.B. weights that recorded no tokenizer (not icod's, or trained on `instr_encodings`)
    // cannot be checked; ones that did must read ids as this dataset gives them.
    if let Some(file_vocab) = meta.get(META_VOCAB) {
        if vocab_json != Some(file_vocab.as_str()) {
            return Err(InitError::Vocabulary { path: shown });
        }
    }
    // A resume checkpoint keeps the model under `model.`, beside optimizer moments.
    let resume = meta.get(META_FORMAT).map(String::as_str) == Some(FORMAT_RESUME);
    let tensors: Vec<(String, Tensor)> = if resume {
        tensors
            .into_iter()
            .filter_map(|(k, t)| Some((k.strip_prefix("model.")?.to_string(), t)))
            .collect()
    } else {
        tensors
            .into_iter()
            .filter(|(k, _)| !k.starts_with(CARRIED_PREFIX))
            .collect()
    };
    // icod's own names are taken as they are; any other through the DUET/GOAT map.
    let known_vars: BTreeSet<String> = varmap
        .data()
        .lock()
        .expect("varmap lock")
        .keys()
        .cloned()
        .collect();
    let renamed = tensors.into_iter().map(|(k, t)| {
        let k = match weights
            .renames
            .iter()
            .find(|(from, _)| k.starts_with(from.as_str()))
        {
            Some((from, to)) => format!("{to}{}", &k[from.len()..]),
            None => k,
        };
        (k, t)
    });
    let (own, foreign): (Vec<_>, Vec<_>) = renamed.partition(|(k, _)| known_vars.contains(k));
    let mapped = to_icod(foreign).map_err(|e| unreadable(e.to_string()))?;
    let mut origin = mapped.origin;
    let mut tensors = mapped.tensors;
    for (k, t) in own {
        origin.insert(k.clone(), k.clone());
        tensors.insert(k, t);
    }
    let data = varmap.data().lock().expect("varmap lock");
    let mut report = InitReport::default();
    let mut pairs = Vec::new();
    // N.B. in name order, so the error names the same tensor every time.
    let mut vars: Vec<_> = data.iter().collect();
    vars.sort_by(|a, b| a.0.cmp(b.0));
    for (name, var) in vars {
        match tensors.get(name) {
            Some(t) if t.dims() != var.dims() => {
                let name = match origin.get(name) {
                    Some(o) if o != name => format!("{name} ({o} in the file)"),
                    _ => name.clone(),
                };
                return Err(InitError::Shape {
                    path: shown,
                    name,
                    file: t.dims().to_vec(),
                    model: var.dims().to_vec(),
                });
            }
            Some(t) => pairs.push((var, t)),
            None => report.missing.push(name.clone()),
        }
    }
    report.missing.sort();
    report.unused = tensors
        .keys()
        .filter(|k| !known_vars.contains(*k))
        .map(|k| origin[k].clone())
        .chain(mapped.unmapped)
        .collect();
    report.unused.sort();
    report.unused.dedup();
    if weights.strict && !report.missing.is_empty() {
        return Err(InitError::Unmapped {
            path: shown,
            missing: report.missing,
        });
    }
    for (var, t) in &pairs {
        t.to_dtype(var.dtype())
            .and_then(|t| var.set(&t))
            .map_err(|e| InitError::Unreadable {
                path: shown.clone(),
                message: e.to_string(),
            })?;
    }
    report.mapped = pairs.len();
    Ok(report)
}

/// A model new in its stage (S1's, S2/S4's student): built from `seed`, then given `init`'s
/// weights when it has some. Returns the report of the load, which the stage logs and
/// reports as metrics ([`init_points`]).
pub fn new_model(
    cfg: &AgentConfig,
    seed: u64,
    init: Option<&WeightsFile>,
    dataset: &Dataset,
) -> anyhow::Result<(Agent, VarMap, Option<InitReport>)> {
    let (agent, varmap) = Agent::build(cfg, seed, &Device::Cpu)?;
    let Some(init) = init else {
        return Ok((agent, varmap, None));
    };
    let vocab_json = dataset.tokenizer_record();
    let report = load_initial_weights(&varmap, cfg, vocab_json.as_deref(), init)?;
    tracing::info!(path = %init.path.display(), "initial weights: {report}");
    Ok((agent, varmap, Some(report)))
}

/// The load's counts as metric points at iteration 0 (`init/variables_set`,
/// `init/variables_missing`, `init/tensors_unused`), so the dashboard shows what a model
/// started from.
pub fn init_points(model: Option<&str>, report: &InitReport) -> Vec<MetricPoint> {
    let key = |k: &str| MetricKey::training(model, k).to_string();
    MetricPoint::at(
        0,
        [
            (key("init/variables_set"), report.mapped as f64),
            (key("init/variables_missing"), report.missing.len() as f64),
            (key("init/tensors_unused"), report.unused.len() as f64),
        ],
    )
}

/// What a weights file is, by its first bytes.
enum Format {
    /// `torch.save` since PyTorch 1.6: a zip archive.
    TorchZip,
    Safetensors,
}

fn format_of(path: &Path) -> Result<Format, InitError> {
    use std::io::Read;
    let mut head = [0u8; 4];
    let n = std::fs::File::open(path)
        .and_then(|mut f| f.read(&mut head))
        .map_err(|e| InitError::Unreadable {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    match &head[..n] {
        [b'P', b'K', 3, 4] => Ok(Format::TorchZip),
        [0x80, ..] => Err(InitError::NotImplemented {
            path: path.display().to_string(),
            what: "reading a PyTorch checkpoint of the legacy (before 1.6) format",
        }),
        _ => Ok(Format::Safetensors),
    }
}

/// The architecture fields no tensor shape reveals must agree: a model with other heads or
/// another activation would run the same weights as another function.
fn check_config(path: &str, file_cfg: &str, cfg: &AgentConfig) -> Result<(), InitError> {
    let file: AgentConfig = serde_json::from_str(file_cfg).map_err(|e| InitError::Unreadable {
        path: path.to_string(),
        message: format!("{META_CONFIG}: {e}"),
    })?;
    let differs = |field: &'static str, a: String, b: String| {
        (a != b).then(|| InitError::Config {
            path: path.to_string(),
            field,
            file: a,
            model: b,
        })
    };
    let checks = [
        differs("heads", file.heads.to_string(), cfg.heads.to_string()),
        differs(
            "activation",
            format!("{:?}", file.activation),
            format!("{:?}", cfg.activation),
        ),
        differs(
            "layer_norm_eps",
            file.layer_norm_eps.to_string(),
            cfg.layer_norm_eps.to_string(),
        ),
    ];
    match checks.into_iter().flatten().next() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests;
