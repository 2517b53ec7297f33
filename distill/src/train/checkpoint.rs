//! Checkpoints as safetensors files.
//!
//! A *model* checkpoint holds the agent's variables under their VarBuilder names and, in the
//! safetensors metadata, the `AgentConfig` (and the vocabulary when the dataset has one), so
//! Python's `safetensors.safe_open(..).metadata()` and icod alike can rebuild the model without
//! a side file. A *resume* checkpoint adds what continuing the same run needs: optimizer
//! moments (`optim.m.*`, `optim.v.*`), the step, the RNG state and the data cursor.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::kd::PROJECTION_PREFIX;
use crate::model::{Agent, AgentConfig};

/// What can go wrong reading or writing a checkpoint; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("{path}: {source}")]
    Candle {
        path: String,
        #[source]
        source: candle::Error,
    },
}

fn invalid(path: &Path, message: impl Into<String>) -> CheckpointError {
    CheckpointError::Invalid {
        path: path.display().to_string(),
        message: message.into(),
    }
}

fn candle_err(path: &Path) -> impl Fn(candle::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Candle {
        path: path.display().to_string(),
        source,
    }
}

pub const META_FORMAT: &str = "icod.format";
pub const META_CONFIG: &str = "icod.agent_config";
pub const META_VOCAB: &str = "icod.vocab";
pub const META_RESUME: &str = "icod.resume";
const FORMAT_MODEL: &str = "icod-model-1";
pub(crate) const FORMAT_RESUME: &str = "icod-resume-1";

/// Everything a resumed run needs besides the weights and moments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResumeState {
    /// Optimizer steps taken (= iterations done).
    pub step: usize,
    /// The run's RNG: seed, stream and word position of ChaCha8.
    pub rng_seed: [u8; 32],
    pub rng_stream: u64,
    pub rng_word_pos: u128,
    /// Data cursor: epoch and position in that epoch's permutation.
    pub epoch: u64,
    pub cursor: usize,
    /// Best validation score so far (SR + SPL on val_unseen) and its step.
    pub best_score: Option<f64>,
    pub best_step: Option<usize>,
    /// Stage-specific state as JSON (e.g. learned weighting parameters live in tensors; this
    /// is for small scalars).
    #[serde(default)]
    pub extra: BTreeMap<String, f64>,
    /// Validation of the best checkpoint so far, per split, so a resumed stage still reports
    /// what its best checkpoint scored.
    #[serde(default)]
    pub best_eval: Vec<(String, crate::eval::Summary)>,
}

/// A varmap's variables by name, sorted: the order checkpoints and exports write them in.
pub fn sorted_vars(varmap: &VarMap) -> Vec<(String, Tensor)> {
    let data = varmap.data().lock().expect("varmap lock");
    let mut vars: Vec<(String, Tensor)> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// Writes named f32 tensors with metadata.
pub fn write_tensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> Result<(), CheckpointError> {
    let mut bytes: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let flat: Vec<f32> = t
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .map_err(candle_err(path))?;
        let raw: Vec<u8> = flat.iter().flat_map(|v| v.to_le_bytes()).collect();
        bytes.push((name.clone(), t.dims().to_vec(), raw));
    }
    let views = bytes
        .iter()
        .map(|(name, shape, raw)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), raw)
                .map(|v| (name.clone(), v))
                .map_err(|e| invalid(path, e.to_string()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| invalid(path, e.to_string()))?;
    }
    // Write to a temporary name and rename, so a crash never leaves half a checkpoint.
    let tmp = path.with_extension("safetensors.partial");
    safetensors::serialize_to_file(views, Some(metadata), &tmp)
        .map_err(|e| invalid(path, e.to_string()))?;
    sort_header(&tmp).map_err(|e| invalid(path, format!("sorting the header: {e}")))?;
    std::fs::rename(&tmp, path).map_err(|e| invalid(path, e.to_string()))
}

/// Rewrites a safetensors file's JSON header in place with its keys in sorted order, so the
/// same tensors and metadata always make the same bytes. N.B. the crate writes `__metadata__`
/// in `HashMap` order, which is random per process: one model's weights saved by two
/// processes had two sha256, so the server scored them twice and the stage cache saw two
/// checkpoints. The same entries make a header of the same length in any order.
fn sort_header(path: &Path) -> std::io::Result<()> {
    use std::io::{Read, Seek, SeekFrom, Write};
    let bad = |e: String| std::io::Error::new(std::io::ErrorKind::InvalidData, e);
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len)?;
    let len = usize::try_from(u64::from_le_bytes(len)).map_err(|e| bad(e.to_string()))?;
    let mut header = vec![0u8; len];
    file.read_exact(&mut header)?;
    // BTreeMaps, not `serde_json::Value`, whose maps keep insertion order when some
    // dependency enables serde_json's `preserve_order`.
    let entries: BTreeMap<String, BTreeMap<String, serde_json::Value>> =
        serde_json::from_slice(&header).map_err(|e| bad(e.to_string()))?;
    let sorted = serde_json::to_vec(&entries).map_err(|e| bad(e.to_string()))?;
    if sorted.len() > len {
        return Err(bad(format!(
            "the sorted header is {} bytes, the written one {len}",
            sorted.len()
        )));
    }
    // The crate pads its header with spaces to 8 bytes; so does this.
    header[..sorted.len()].copy_from_slice(&sorted);
    header[sorted.len()..].fill(b' ');
    file.seek(SeekFrom::Start(8))?;
    file.write_all(&header)
}

/// Tensors by name and the string metadata of a safetensors file.
pub type TensorsAndMetadata = (HashMap<String, Tensor>, HashMap<String, String>);

/// Reads all tensors and the metadata of a safetensors file.
pub fn read_tensors(path: &Path) -> Result<TensorsAndMetadata, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|e| invalid(path, e.to_string()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| invalid(path, format!("not a safetensors file: {e}")))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let tensors =
        candle::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(candle_err(path))?;
    Ok((tensors, metadata))
}

/// Saves a model checkpoint.
pub fn save_model(
    path: &Path,
    varmap: &VarMap,
    cfg: &AgentConfig,
    vocab_json: Option<&str>,
) -> Result<(), CheckpointError> {
    save_model_carrying(path, varmap, None, cfg, vocab_json)
}

/// Name prefix, in a model checkpoint, of the KD projections the model learned with as a
/// student: `aux.kd_proj.{ability}.{weight,bias}`, the names of the resume checkpoints.
pub const CARRIED_PREFIX: &str = "aux.";

/// [`save_model`] plus the KD projections (`kd_proj.*`) among the training-only variables
/// `aux`, under [`CARRIED_PREFIX`]: S3 continues the student's S2 projections (the public code
/// keeps them as parameters of the model). Loading the model ignores them.
pub fn save_model_carrying(
    path: &Path,
    varmap: &VarMap,
    aux: Option<&VarMap>,
    cfg: &AgentConfig,
    vocab_json: Option<&str>,
) -> Result<(), CheckpointError> {
    let mut meta = HashMap::new();
    meta.insert(META_FORMAT.to_string(), FORMAT_MODEL.to_string());
    meta.insert(
        META_CONFIG.to_string(),
        serde_json::to_string(cfg).expect("config serialises"),
    );
    if let Some(v) = vocab_json {
        meta.insert(META_VOCAB.to_string(), v.to_string());
    }
    let mut tensors = sorted_vars(varmap);
    if let Some(aux) = aux {
        let projection = format!("{PROJECTION_PREFIX}.");
        tensors.extend(
            sorted_vars(aux)
                .into_iter()
                .filter(|(k, _)| k.starts_with(&projection))
                .map(|(k, t)| (format!("{CARRIED_PREFIX}{k}"), t)),
        );
    }
    write_tensors(path, &tensors, meta)
}

/// A model loaded from a checkpoint.
pub struct LoadedModel {
    pub agent: Agent,
    pub varmap: VarMap,
    pub config: AgentConfig,
    pub vocab_json: Option<String>,
    /// The KD projections saved with it ([`save_model_carrying`]), by variable name
    /// (`kd_proj.…`); empty when it was never a student.
    pub carried: HashMap<String, Tensor>,
}

/// Sets the KD projections among `aux`'s variables from `carried` ([`LoadedModel::carried`]);
/// returns how many were set. Refuses, changing nothing, unless every projection variable is
/// there with its shape: the reason names the first that is not.
pub fn adopt_projections(aux: &VarMap, carried: &HashMap<String, Tensor>) -> Result<usize, String> {
    let data = aux.data().lock().expect("varmap lock");
    let projection = format!("{PROJECTION_PREFIX}.");
    let mut pairs = Vec::new();
    for (name, var) in data.iter().filter(|(k, _)| k.starts_with(&projection)) {
        let t = carried
            .get(name)
            .ok_or_else(|| format!("the checkpoint has no {name}"))?;
        if t.dims() != var.dims() {
            return Err(format!(
                "{name} has shape {:?} in the checkpoint, {:?} here",
                t.dims(),
                var.dims()
            ));
        }
        pairs.push((var, t));
    }
    for (var, t) in &pairs {
        var.set(t).map_err(|e| e.to_string())?;
    }
    Ok(pairs.len())
}

/// Copies tensors named `{prefix}{var}` into the variables of `varmap`, checking that every
/// variable is present with its shape.
pub fn assign_vars(
    path: &Path,
    varmap: &VarMap,
    tensors: &HashMap<String, Tensor>,
    prefix: &str,
) -> Result<(), CheckpointError> {
    let data = varmap.data().lock().expect("varmap lock");
    for (name, var) in data.iter() {
        let key = format!("{prefix}{name}");
        let t = tensors
            .get(&key)
            .ok_or_else(|| invalid(path, format!("missing tensor {key}")))?;
        if t.dims() != var.dims() {
            return Err(invalid(
                path,
                format!(
                    "tensor {key} has shape {:?}, the model {:?}",
                    t.dims(),
                    var.dims()
                ),
            ));
        }
        var.set(t).map_err(candle_err(path))?;
    }
    Ok(())
}

/// The `AgentConfig` of a model (or resume) checkpoint, read from the safetensors header alone:
/// no tensor is read, so it is cheap even for a paper-size model (the worker uses it to look up
/// a model's measured FPS, which depends only on the architecture).
pub fn read_config(path: &Path) -> Result<AgentConfig, CheckpointError> {
    use std::io::Read;
    let err = |e: std::io::Error| invalid(path, e.to_string());
    let mut file = std::fs::File::open(path).map_err(err)?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(err)?;
    // The safetensors crate's own limit on the header size.
    let len = u64::from_le_bytes(len);
    if len > 100_000_000 {
        return Err(invalid(path, "not a safetensors file: header too large"));
    }
    let mut header = vec![0u8; len as usize];
    file.read_exact(&mut header).map_err(err)?;
    let header: serde_json::Value = serde_json::from_slice(&header)
        .map_err(|e| invalid(path, format!("not a safetensors file: {e}")))?;
    let config_json = header
        .get("__metadata__")
        .and_then(|m| m.get(META_CONFIG))
        .and_then(|c| c.as_str())
        .ok_or_else(|| {
            invalid(
                path,
                format!("no {META_CONFIG} in the metadata: not an icod checkpoint"),
            )
        })?;
    serde_json::from_str(config_json).map_err(|e| invalid(path, format!("{META_CONFIG}: {e}")))
}

/// Loads a model checkpoint (or the model part of a resume checkpoint).
pub fn load_model(path: &Path) -> Result<LoadedModel, CheckpointError> {
    let (tensors, meta) = read_tensors(path)?;
    let config_json = meta.get(META_CONFIG).ok_or_else(|| {
        invalid(
            path,
            format!("no {META_CONFIG} in the metadata: not an icod checkpoint"),
        )
    })?;
    let config: AgentConfig = serde_json::from_str(config_json)
        .map_err(|e| invalid(path, format!("{META_CONFIG}: {e}")))?;
    let (agent, varmap) = Agent::build(&config, 0, &Device::Cpu).map_err(candle_err(path))?;
    let prefix = if meta.get(META_FORMAT).map(String::as_str) == Some(FORMAT_RESUME) {
        "model."
    } else {
        ""
    };
    assign_vars(path, &varmap, &tensors, prefix)?;
    let carried = tensors
        .into_iter()
        .filter_map(|(k, t)| {
            let name = k.strip_prefix(CARRIED_PREFIX)?;
            name.starts_with(&format!("{PROJECTION_PREFIX}."))
                .then(|| (name.to_string(), t))
        })
        .collect();
    Ok(LoadedModel {
        agent,
        varmap,
        config,
        vocab_json: meta.get(META_VOCAB).cloned(),
        carried,
    })
}

/// Saves a resume checkpoint: weights, optimizer moments and [`ResumeState`].
pub fn save_resume(
    path: &Path,
    varmap: &VarMap,
    cfg: &AgentConfig,
    optimizer_state: Vec<(String, Tensor)>,
    state: &ResumeState,
) -> Result<(), CheckpointError> {
    save_resume_with_aux(path, varmap, None, cfg, optimizer_state, state)
}

/// [`save_resume`] plus the training-only variables of `aux` (KD projections, learned
/// weights) under `aux.`: they are part of the run, not of the model.
pub fn save_resume_with_aux(
    path: &Path,
    varmap: &VarMap,
    aux: Option<&VarMap>,
    cfg: &AgentConfig,
    optimizer_state: Vec<(String, Tensor)>,
    state: &ResumeState,
) -> Result<(), CheckpointError> {
    let mut tensors: Vec<(String, Tensor)> = sorted_vars(varmap)
        .into_iter()
        .map(|(k, t)| (format!("model.{k}"), t))
        .collect();
    if let Some(aux) = aux {
        tensors.extend(
            sorted_vars(aux)
                .into_iter()
                .map(|(k, t)| (format!("aux.{k}"), t)),
        );
    }
    tensors.extend(
        optimizer_state
            .into_iter()
            .map(|(k, t)| (format!("optim.{k}"), t)),
    );
    let mut meta = HashMap::new();
    meta.insert(META_FORMAT.to_string(), FORMAT_RESUME.to_string());
    meta.insert(
        META_CONFIG.to_string(),
        serde_json::to_string(cfg).expect("config serialises"),
    );
    meta.insert(
        META_RESUME.to_string(),
        serde_json::to_string(state).expect("state serialises"),
    );
    write_tensors(path, &tensors, meta)
}

/// A resume checkpoint read back.
pub struct Resume {
    pub tensors: HashMap<String, Tensor>,
    pub state: ResumeState,
    pub config: AgentConfig,
}

impl Resume {
    /// The optimizer moments with the `optim.` prefix removed.
    pub fn optimizer_state(&self) -> HashMap<String, Tensor> {
        self.tensors
            .iter()
            .filter_map(|(k, t)| k.strip_prefix("optim.").map(|k| (k.to_string(), t.clone())))
            .collect()
    }
}

pub fn load_resume(path: &Path) -> Result<Resume, CheckpointError> {
    let (tensors, meta) = read_tensors(path)?;
    if meta.get(META_FORMAT).map(String::as_str) != Some(FORMAT_RESUME) {
        return Err(invalid(path, "not an icod resume checkpoint"));
    }
    let state: ResumeState = serde_json::from_str(
        meta.get(META_RESUME)
            .ok_or_else(|| invalid(path, format!("no {META_RESUME} in the metadata")))?,
    )
    .map_err(|e| invalid(path, format!("{META_RESUME}: {e}")))?;
    let config: AgentConfig = serde_json::from_str(
        meta.get(META_CONFIG)
            .ok_or_else(|| invalid(path, format!("no {META_CONFIG} in the metadata")))?,
    )
    .map_err(|e| invalid(path, format!("{META_CONFIG}: {e}")))?;
    Ok(Resume {
        tensors,
        state,
        config,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn read_config_reads_the_header_only_config() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        let cfg = AgentConfig::preset("tiny-s").unwrap();
        let (_agent, varmap) = Agent::build(&cfg, 0, &Device::Cpu).unwrap();
        save_model(&path, &varmap, &cfg, None).unwrap();
        assert_eq!(read_config(&path).unwrap(), cfg);
        assert_eq!(
            read_config(&path).unwrap(),
            load_model(&path).unwrap().config
        );

        let bare = dir.path().join("bare.safetensors");
        let t = Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap();
        write_tensors(&bare, &[("t".into(), t)], HashMap::new()).unwrap();
        let e = read_config(&bare).unwrap_err().to_string();
        assert!(e.contains(META_CONFIG), "{e}");
        std::fs::write(&bare, b"nope").unwrap();
        assert!(read_config(&bare).is_err());
    }

    /// The same tensors and metadata make the same bytes, whatever order the metadata's
    /// `HashMap` iterates in: its keys (and the tensors') are written sorted.
    #[test]
    fn the_same_tensors_and_metadata_make_the_same_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let tensors = vec![
            (
                "b".to_string(),
                Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap(),
            ),
            ("a".to_string(), Tensor::new(&[3f32], &Device::Cpu).unwrap()),
        ];
        let keys: Vec<String> = (0..12).map(|i| format!("key-{i:02}")).collect();
        let mut written = Vec::new();
        for (n, order) in [keys.clone(), keys.iter().rev().cloned().collect()]
            .into_iter()
            .enumerate()
        {
            // A new map each time: its own random iteration order.
            let metadata: HashMap<String, String> = order
                .iter()
                .map(|k| (k.clone(), format!("value of {k}")))
                .collect();
            let path = dir.path().join(format!("{n}.safetensors"));
            write_tensors(&path, &tensors, metadata.clone()).unwrap();
            let (read, meta) = read_tensors(&path).unwrap();
            assert_eq!(meta, metadata, "the metadata reads back");
            assert_eq!(read["b"].to_vec1::<f32>().unwrap(), vec![1.0, 2.0]);
            written.push(std::fs::read(&path).unwrap());
        }
        assert_eq!(written[0], written[1]);
        let header = String::from_utf8_lossy(&written[0][8..]).to_string();
        let at: Vec<usize> = keys
            .iter()
            .map(|k| header.find(&format!("\"{k}\"")).expect("key in the header"))
            .collect();
        assert!(
            at.windows(2).all(|w| w[0] < w[1]),
            "metadata keys sorted: {at:?}"
        );
    }

    /// A student's KD projections ride along in its model checkpoint and are adopted into a
    /// new stage's projections of the same shapes; its other training-only variables stay
    /// behind, and projections of another width are refused with the tensor's name.
    #[test]
    fn kd_projections_ride_along_in_a_model_checkpoint() {
        use crate::kd::KdProjections;
        use crate::model::Ability;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("student.safetensors");
        let cfg = AgentConfig::preset("tiny-s").unwrap();
        let (_agent, varmap) = Agent::build(&cfg, 0, &Device::Cpu).unwrap();
        let abilities = [Ability::Text, Ability::Decision];
        let aux = VarMap::new();
        KdProjections::seeded(&aux, &abilities, 4, 6, 1, &Device::Cpu).unwrap();
        aux.get(
            3,
            "learned.theta",
            candle_nn::Init::Const(0.5),
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        save_model_carrying(&path, &varmap, Some(&aux), &cfg, None).unwrap();
        let loaded = load_model(&path).unwrap();
        let mut names: Vec<&String> = loaded.carried.keys().collect();
        names.sort();
        assert_eq!(names, ["kd_proj.text.bias", "kd_proj.text.weight"]);

        let fresh = VarMap::new();
        KdProjections::seeded(&fresh, &abilities, 4, 6, 2, &Device::Cpu).unwrap();
        assert_eq!(adopt_projections(&fresh, &loaded.carried), Ok(2));
        let weight = |m: &VarMap| {
            m.data().lock().unwrap()["kd_proj.text.weight"]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(weight(&fresh), weight(&aux));

        let wider = VarMap::new();
        KdProjections::seeded(&wider, &abilities, 4, 8, 2, &Device::Cpu).unwrap();
        let before = weight(&wider);
        let e = adopt_projections(&wider, &loaded.carried).unwrap_err();
        assert!(e.contains("kd_proj.text."), "{e}");
        assert_eq!(weight(&wider), before, "nothing changed");
        assert!(load_model(&path).is_ok() && save_model(&path, &varmap, &cfg, None).is_ok());
        assert!(load_model(&path).unwrap().carried.is_empty());
    }
}
