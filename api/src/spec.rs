//! The chain spec: what a researcher writes (TOML on disk, JSON over the wire) to ask for a
//! chain L → B → M → S, and its expansion into stages.
//!
//! Validation happens once, here, and every error names the field by its path in the spec
//! (`models.B.hidden`, `chain[2]`, `s1.lr`), so the message points at the line to fix.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::agent::{AgentConfig, AgentSpec};
use crate::kd::KdConfig;
use crate::placement::Placement;

/// A whole chain request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChainSpec {
    /// A label for people; not an id.
    pub name: String,
    pub dataset: DatasetSpec,
    /// Models by name; the chain refers to them.
    pub models: BTreeMap<String, AgentSpec>,
    /// Teacher first, smallest student last, e.g. `["L", "B", "M", "S"]`.
    pub chain: Vec<String>,
    /// S1 (training the first model from scratch).
    #[serde(default)]
    pub s1: StageSettings,
    /// S2 (the first student distilled from the frozen S1 model).
    #[serde(default)]
    pub s2: StageSettings,
    /// Every S3 (teacher and student co-trained). The paper lowers the learning rate here
    /// (5e-6 against 5e-5, Sec. 5.1); set `lr` accordingly, the default is the shared one.
    #[serde(default)]
    pub s3: StageSettings,
    /// Every S4 (a refined student teaching the next model); absent = the `[s2]` settings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s4: Option<StageSettings>,
    /// What S2–S4 distil and how (MAKD, MKRW, MKTD).
    #[serde(default)]
    pub kd: KdConfig,
    /// Reuse a finished stage with the same cache key (kind, resolved config, inputs' sha256,
    /// dataset fingerprint, code version) instead of training it again. Off (`false`) to force
    /// every stage of this chain to run, e.g. to check that a result reproduces.
    #[serde(default = "default_cache")]
    pub cache: bool,
    /// How the server retries a stage that fails (a lost worker never counts as a failure).
    #[serde(default, skip_serializing_if = "is_default")]
    pub retry: RetrySettings,
    /// Labels that group chains into a sweep (`icod submit --tag`, `icod compare --tag`); they
    /// change nothing a stage computes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tags: Vec<String>,
    /// What the workers running this chain's stages must have, per stage kind and per model
    /// (`crate::placement`); they change nothing a stage computes.
    #[serde(default, skip_serializing_if = "Placement::is_empty")]
    pub placement: Placement,
}

/// At most this many tags per chain.
pub const MAX_TAGS: usize = 16;

/// `[retry]`: failed attempts a stage may have, and the backoff before the next one (it
/// doubles after each further failure). Unset fields take the server's defaults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RetrySettings {
    pub max_attempts: Option<u32>,
    pub backoff_seconds: Option<f64>,
}

impl RetrySettings {
    fn validate(&self) -> Result<(), SpecError> {
        if let Some(n) = self.max_attempts {
            if !(1..=100).contains(&n) {
                return Err(err(
                    "retry.max_attempts",
                    format!("must be in 1..=100, got {n}"),
                ));
            }
        }
        if let Some(b) = self.backoff_seconds {
            if !(b.is_finite() && b > 0.0 && b <= 86_400.0) {
                return Err(err(
                    "retry.backoff_seconds",
                    format!("must be in (0, 86400] seconds, got {b}"),
                ));
            }
        }
        Ok(())
    }
}

fn default_cache() -> bool {
    true
}

/// Where the episodes come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub enum DatasetSpec {
    /// Seeded synthetic houses, generated wherever the chain runs (identical bytes per seed).
    Synthetic(SyntheticSpec),
    /// An R2R-format directory on disk (see `icod dataset check`).
    R2r(R2rSpec),
}

/// The synthetic generator's knobs (defaults are the generator's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SyntheticSpec {
    pub seed: u64,
    pub houses: Option<usize>,
    pub unseen_houses: Option<usize>,
    pub paths_per_house: Option<usize>,
    pub feature_dim: Option<usize>,
    /// Standard deviation of the Gaussian noise added to every feature component.
    pub noise: Option<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct R2rSpec {
    /// The dataset directory (on a worker: relative to its `--data-root`).
    pub path: PathBuf,
    /// When given, the dataset read must have this fingerprint (`icod dataset check` prints it).
    pub fingerprint: Option<String>,
    /// A subword tokenizer for the instructions, relative to the dataset directory: a
    /// Hugging Face `tokenizer.json` (WordPiece, BPE, …) or a BERT `vocab.txt`. Absent = the
    /// word vocabulary built from the train split; annotations with `instr_encodings` use
    /// those ids as given and take none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer: Option<PathBuf>,
}

impl R2rSpec {
    /// The path must name a directory inside the data root it is resolved against (a worker's
    /// `--data-root`, the current directory for `icod run`): not empty, not absolute, and with
    /// no `..` component. A chain spec comes from whoever may submit one, and the worker that
    /// reads it must not be pointed at the rest of its machine (`../../../../etc`).
    pub fn check_path(&self) -> Result<(), SpecError> {
        check_relative("dataset.r2r.path", &self.path, "the data root")?;
        if let Some(t) = &self.tokenizer {
            check_relative("dataset.r2r.tokenizer", t, "the dataset directory")?;
        }
        Ok(())
    }
}

/// `path` names something inside the directory `within` describes: not empty, not absolute,
/// no `..` component.
fn check_relative(field: &str, path: &std::path::Path, within: &str) -> Result<(), SpecError> {
    use std::path::Component;
    if path.as_os_str().is_empty() {
        return Err(err(field, "must not be empty"));
    }
    for c in path.components() {
        match c {
            Component::Prefix(_) | Component::RootDir => {
                return Err(err(
                    field,
                    format!(
                        "must be relative to {within}, not absolute: {}",
                        path.display()
                    ),
                ))
            }
            Component::ParentDir => {
                return Err(err(
                    field,
                    format!(
                        "must stay inside {within}: no '..' component, got {}",
                        path.display()
                    ),
                ))
            }
            Component::CurDir | Component::Normal(_) => {}
        }
    }
    Ok(())
}

/// The knobs of S1, with the defaults the demo uses.
/// The settings of S1 (kept under its old name).
pub type S1Settings = StageSettings;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageSettings {
    pub iterations: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// Linear warm-up from 0 to `lr` over this many iterations.
    pub warmup_steps: usize,
    /// After the warm-up: `constant` (GOAT's released R2R run), or `cosine`, a cosine decay to
    /// lr/10 at the last iteration (VLN-MAGIC's distillation script, with 2000 warm-up steps).
    #[serde(skip_serializing_if = "is_default")]
    pub lr_schedule: LrSchedule,
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// What a rollout's losses are averaged over: `episodes` (the default: summed over each
    /// episode's decisions and averaged over the batch's episodes, as DUET, GOAT and VLN-MAGIC
    /// divide `ml_loss` and the KD losses by the batch size) or `decisions` (a mean per decision,
    /// icod before issue 17). With Adam the scale matters little in S1; in S2–S4 it is the
    /// balance α strikes between the KD terms and the cross-entropy.
    #[serde(skip_serializing_if = "is_default")]
    pub loss_mean_over: LossMean,
    /// Weight of the teacher-forcing rollout's loss.
    pub teacher_forcing_weight: f64,
    /// Weight of the sampling rollout's loss.
    pub sample_weight: f64,
    /// The first this many iterations use the teacher-forcing rollout alone (weight 1).
    /// N.B. DUET and GOAT sample from a *pre-trained* model; sampling from a random one yields
    /// off-path states whose expert targets the instruction does not describe, which stalls
    /// learning from scratch (measured on the demo houses). 0 = the paper's mix from the start.
    pub teacher_forcing_only: usize,
    /// The first this many iterations are grounding pre-training (`train::grounding` in
    /// icod-distill): each view of a reference path learns which instruction of the batch
    /// describes it, through the cross-modal encoders' first cross-attention. A light stand-in
    /// for the pre-trained weights the paper's teachers start from. Counted in `iterations`.
    /// S1, and the students from scratch of S2 and S4; not S3. 0 = none.
    pub grounding_iterations: usize,
    /// Episodes per grounding batch: each view is told apart from the other instructions.
    pub grounding_batch_size: usize,
    /// Each batch is split into this many shards, rolled out and back-propagated on as many
    /// threads, their gradients summed: data parallelism over a machine's cores. A run's
    /// numbers depend on it (each shard has its own RNG stream), not on the cores there are.
    /// Every phase of every stage shards: grounding, imitation (S1) and distillation (S2–S4).
    /// 1 = one thread.
    pub shards: usize,
    /// Decisions per episode at most (R2R: 15).
    pub max_action_len: usize,
    /// Validate every this many iterations (and at the end).
    pub eval_every: usize,
    /// Episodes per validation batch.
    pub eval_batch_size: usize,
    /// Validate on at most this many episodes per split (0 = all).
    pub eval_episodes: usize,
    /// Write a resume checkpoint every this many iterations (0 = only when stopped).
    pub resume_every: usize,
    pub seed: u64,
    /// What a stage picks its best checkpoint by (on val_unseen, else val_seen). The paper
    /// selects R2R models by SR + SPL and RxR models by SR + sDTW (Table 6); an RxR chain sets
    /// `select_by = "sr+sdtw"` in each stage's table.
    #[serde(skip_serializing_if = "is_default")]
    pub select_by: SelectionMetric,
}

/// What a rollout's losses are averaged over.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossMean {
    /// Summed over an episode's decisions, averaged over episodes.
    #[default]
    Episodes,
    /// Averaged over every decision of the batch.
    Decisions,
}

/// The learning rate after the warm-up.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    #[default]
    Constant,
    Cosine,
}

/// The validation score a stage ranks its checkpoints by.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum SelectionMetric {
    /// Success rate plus SPL: R2R's rule (the paper's Sec. 5, DUET's and GOAT's scripts).
    #[default]
    #[serde(rename = "sr+spl")]
    SrSpl,
    /// Success rate plus sDTW: RxR's rule (Table 6 reports RxR by SR, nDTW and sDTW).
    #[serde(rename = "sr+sdtw")]
    SrSdtw,
}

impl Default for StageSettings {
    fn default() -> Self {
        StageSettings {
            iterations: 300,
            batch_size: 16,
            lr: 1e-3,
            warmup_steps: 20,
            lr_schedule: LrSchedule::Constant,
            weight_decay: 0.01,
            max_grad_norm: 40.0,
            loss_mean_over: LossMean::Episodes,
            teacher_forcing_weight: 0.2,
            sample_weight: 1.0,
            teacher_forcing_only: 0,
            grounding_iterations: 0,
            grounding_batch_size: 64,
            shards: 1,
            max_action_len: 15,
            eval_every: 100,
            eval_batch_size: 64,
            eval_episodes: 0,
            resume_every: 50,
            seed: 0,
            select_by: SelectionMetric::SrSpl,
        }
    }
}

/// A spec that cannot run, and which field says so.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct SpecError {
    /// Path of the field in the spec, e.g. `models.B.hidden`.
    pub field: String,
    pub message: String,
}

fn err(field: impl Into<String>, message: impl Into<String>) -> SpecError {
    SpecError {
        field: field.into(),
        message: message.into(),
    }
}

/// Upper bounds that catch typos (an extra zero) rather than limit real use.
const MAX_ITERATIONS: usize = 10_000_000;
const MAX_BATCH: usize = 4096;
const MAX_LR: f64 = 1.0;

impl ChainSpec {
    /// Reads a TOML spec; syntax and type errors carry the line.
    pub fn from_toml(text: &str) -> Result<Self, SpecError> {
        let spec: ChainSpec = toml::from_str(text).map_err(|e| {
            let field = e
                .span()
                .map(|s| {
                    let line = text[..s.start.min(text.len())].matches('\n').count() + 1;
                    format!("line {line}")
                })
                .unwrap_or_else(|| "spec".to_string());
            err(field, e.message().to_string())
        })?;
        spec.validate()?;
        Ok(spec)
    }

    /// Checks everything that can be checked without the dataset.
    pub fn validate(&self) -> Result<(), SpecError> {
        if self.name.trim().is_empty() {
            return Err(err("name", "must not be empty"));
        }
        match &self.dataset {
            DatasetSpec::Synthetic(s) => {
                for (field, v) in [
                    ("houses", s.houses),
                    ("unseen_houses", s.unseen_houses),
                    ("paths_per_house", s.paths_per_house),
                ] {
                    if v == Some(0) {
                        return Err(err(
                            format!("dataset.synthetic.{field}"),
                            "must be at least 1",
                        ));
                    }
                }
                if let Some(n) = s.noise {
                    if !(n.is_finite() && (0.0..=10.0).contains(&n)) {
                        return Err(err("dataset.synthetic.noise", "must be in 0..=10"));
                    }
                }
                if let Some(d) = s.feature_dim {
                    if !(8..=4096).contains(&d) {
                        return Err(err("dataset.synthetic.feature_dim", "must be in 8..=4096"));
                    }
                }
            }
            DatasetSpec::R2r(r) => {
                r.check_path()?;
                if let Some(f) = &r.fingerprint {
                    if f.len() != 64 || !f.bytes().all(|b| b.is_ascii_hexdigit()) {
                        return Err(err(
                            "dataset.r2r.fingerprint",
                            "must be 64 hex digits (a sha256)",
                        ));
                    }
                }
            }
        }
        if self.chain.is_empty() {
            return Err(err("chain", "must name at least one model"));
        }
        for (i, name) in self.chain.iter().enumerate() {
            if !self.models.contains_key(name) {
                return Err(err(
                    format!("chain[{i}]"),
                    format!(
                        "names model {name:?}, which [models] does not define (defined: {})",
                        self.models.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
            if self.chain[..i].contains(name) {
                return Err(err(
                    format!("chain[{i}]"),
                    format!("model {name:?} appears twice"),
                ));
            }
        }
        for (name, model) in &self.models {
            if !valid_name(name) {
                return Err(err(
                    format!("models.{name}"),
                    "model names are 1-32 letters, digits, '-' or '_'",
                ));
            }
            model
                .clone()
                .into_config()
                .map_err(|e| err(format!("models.{name}.{}", e.field()), e.to_string()))?;
            check_init(name, model)?;
        }
        self.check_one_text_length()?;
        if self.tags.len() > MAX_TAGS {
            return Err(err(
                "tags",
                format!("at most {MAX_TAGS} tags, got {}", self.tags.len()),
            ));
        }
        for (i, tag) in self.tags.iter().enumerate() {
            if !valid_name(tag) {
                return Err(err(
                    format!("tags[{i}]"),
                    format!("{tag:?}: tags are 1-32 letters, digits, '-' or '_'"),
                ));
            }
        }
        self.check_s1_iterations()?;
        self.s1.validate("s1")?;
        self.s2.validate("s2")?;
        self.s3.validate("s3")?;
        if let Some(s4) = &self.s4 {
            s4.validate("s4")?;
        }
        self.retry.validate()?;
        let models: Vec<&str> = self.models.keys().map(String::as_str).collect();
        self.placement
            .validate(&models)
            .map_err(|e| err(format!("placement.{}", e.key), e.message))?;
        self.kd
            .validate()
            .map_err(|e| err(format!("kd.{}", e.field()), e.reason.clone()))
    }

    /// Every model of the chain reads the instructions cut to one length: a teacher and its
    /// student see the same token sequence, and MAKD compares their text attention maps token
    /// by token (Sec. 4.1), so two lengths fail inside S2 with a shape error. Refused here, with
    /// the field that differs from the chain's first model.
    fn check_one_text_length(&self) -> Result<(), SpecError> {
        let length = |name: &String| {
            self.models[name]
                .clone()
                .into_config()
                .map(|c| c.max_text_len)
                .map_err(|e| err(format!("models.{name}.{}", e.field()), e.to_string()))
        };
        let Some(first) = self.chain.first() else {
            return Ok(());
        };
        let expected = length(first)?;
        for name in &self.chain[1..] {
            let got = length(name)?;
            if got != expected {
                return Err(err(
                    format!("models.{name}.max_text_len"),
                    format!(
                        "is {got} but models.{first}.max_text_len is {expected}: the models of a \
                         chain must read instructions of one length (set max_text_len on both)"
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `s1.iterations = 0` trains nothing: S1 only validates the weights the first model is
    /// given (`init`), so the chain starts at S2 from a trained teacher (issue 18). Without
    /// `init` there would be nothing to start from.
    fn check_s1_iterations(&self) -> Result<(), SpecError> {
        if self.s1.iterations > 0 {
            return Ok(());
        }
        let first = self.chain.first().expect("checked: the chain is not empty");
        if self.models[first].init.is_none() {
            return Err(err(
                "s1.iterations",
                format!(
                    "0 skips S1's training, which needs weights to start from: set models.{first}.init \
                     (or give S1 at least 1 iteration)"
                ),
            ));
        }
        if self.s1.grounding_iterations > 0 {
            return Err(err(
                "s1.grounding_iterations",
                "must be 0 when s1.iterations is 0",
            ));
        }
        Ok(())
    }

    /// The settings a stage of `kind` runs with.
    pub fn settings(&self, kind: StageKind) -> &StageSettings {
        match kind {
            StageKind::S1 => &self.s1,
            StageKind::S2 => &self.s2,
            StageKind::S3 => &self.s3,
            StageKind::S4 => self.s4.as_ref().unwrap_or(&self.s2),
        }
    }

    /// The resolved config of a model, with vocabulary and feature width taken from the
    /// dataset unless the spec sets them.
    pub fn model_config(
        &self,
        name: &str,
        dataset_vocab: Option<usize>,
        dataset_feat_dim: Option<usize>,
    ) -> Result<AgentConfig, SpecError> {
        let spec = self
            .models
            .get(name)
            .ok_or_else(|| err("chain", format!("no model {name:?}")))?;
        crate::agent::resolve_model_config(spec, dataset_vocab, dataset_feat_dim)
            .map_err(|e| err(format!("models.{name}.{}", e.field()), e.to_string()))
    }

    /// The chain's stages in the order they run.
    pub fn stages(&self) -> Vec<StagePlan> {
        plan(&self.chain)
    }
}

/// Whether a field holds its default, so the stored spec leaves it out (serde's
/// `skip_serializing_if`): specs written before a setting existed keep their form.
fn is_default<T: Default + PartialEq>(value: &T) -> bool {
    *value == T::default()
}

/// The longest `init` accepted: a path or an id, not a document.
const MAX_INIT_LEN: usize = 1024;

/// `models.X.init` names something (a path or an id; what it names is checked where it is
/// resolved: by `icod run` on disk, by the server among its checkpoints), and `init_strict`
/// comes with it.
fn check_init(name: &str, model: &AgentSpec) -> Result<(), SpecError> {
    if let Some(names) = &model.init_names {
        let field = format!("models.{name}.init_names");
        if model.init.is_none() {
            return Err(err(
                field,
                format!("only means something with models.{name}.init"),
            ));
        }
        if names.len() > 256 {
            return Err(err(
                field,
                format!("at most 256 renames, got {}", names.len()),
            ));
        }
        if let Some((from, _)) = names
            .iter()
            .find(|(k, v)| k.is_empty() || k.len() > 256 || v.len() > 256)
        {
            return Err(err(
                field,
                format!(
                    "{from:?}: a prefix to rename is 1-256 bytes, and so at most is its new name"
                ),
            ));
        }
    }
    match &model.init {
        None if model.init_strict.is_some() => Err(err(
            format!("models.{name}.init_strict"),
            format!("only means something with models.{name}.init"),
        )),
        Some(init) if init.trim().is_empty() => {
            Err(err(format!("models.{name}.init"), "must not be empty"))
        }
        Some(init) if init.len() > MAX_INIT_LEN || init.contains('\0') => Err(err(
            format!("models.{name}.init"),
            format!("must be a path or an id of at most {MAX_INIT_LEN} bytes, without NUL"),
        )),
        _ => Ok(()),
    }
}

fn valid_name(name: &str) -> bool {
    (1..=32).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

impl StageSettings {
    fn validate(&self, at: &str) -> Result<(), SpecError> {
        let f = |name: &str| format!("{at}.{name}");
        // S1 may train nothing (`check_s1_iterations` says when).
        let min_iterations = usize::from(at != "s1");
        for (name, v, min) in [
            ("iterations", self.iterations, min_iterations),
            ("batch_size", self.batch_size, 1),
            ("max_action_len", self.max_action_len, 1),
            ("eval_every", self.eval_every, 1),
            ("eval_batch_size", self.eval_batch_size, 1),
        ] {
            if v < min {
                return Err(err(f(name), format!("must be at least {min}")));
            }
        }
        if self.iterations > MAX_ITERATIONS {
            return Err(err(
                f("iterations"),
                format!("must be at most {MAX_ITERATIONS}"),
            ));
        }
        if self.batch_size > MAX_BATCH || self.eval_batch_size > MAX_BATCH {
            return Err(err(f("batch_size"), format!("must be at most {MAX_BATCH}")));
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr <= MAX_LR) {
            return Err(err(
                f("lr"),
                format!("must be in (0, {MAX_LR}], got {}", self.lr),
            ));
        }
        for (name, v) in [
            ("weight_decay", self.weight_decay),
            ("teacher_forcing_weight", self.teacher_forcing_weight),
            ("sample_weight", self.sample_weight),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(
                    f(name),
                    format!("must be a finite number ≥ 0, got {v}"),
                ));
            }
        }
        if !(1..=64).contains(&self.shards) {
            return Err(err(f("shards"), "must be in 1..=64"));
        }
        if self.grounding_iterations > 0 && at == "s3" {
            return Err(err(
                f("grounding_iterations"),
                "S3 co-trains models that are already trained; grounding pre-training is for a model from scratch (s1, s2, s4)",
            ));
        }
        if self.grounding_iterations > 0 && self.grounding_iterations >= self.iterations {
            return Err(err(
                f("grounding_iterations"),
                format!(
                    "must be less than iterations ({}): imitation learning needs at least one",
                    self.iterations
                ),
            ));
        }
        if self.grounding_iterations > 0 && !(2..=MAX_BATCH).contains(&self.grounding_batch_size) {
            return Err(err(
                f("grounding_batch_size"),
                format!("must be in 2..={MAX_BATCH}: a view is told apart from the others"),
            ));
        }
        if !(self.max_grad_norm.is_finite() && self.max_grad_norm > 0.0) {
            return Err(err(f("max_grad_norm"), "must be a finite number > 0"));
        }
        if self.teacher_forcing_weight + self.sample_weight == 0.0 {
            return Err(err(
                f("sample_weight"),
                "the two rollout weights cannot both be 0",
            ));
        }
        Ok(())
    }
}

/// The kinds of stage in a chain (Sec. 4.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub enum StageKind {
    /// Train the first model from scratch (imitation learning).
    S1,
    /// Distill a student from a frozen teacher trained in S1.
    S2,
    /// Co-train teacher and student, each the other's teacher.
    S3,
    /// A refined student (from S3) teaches the next, smaller model.
    S4,
}

/// A stage kind that is none of `s1`–`s4`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown stage kind {0:?}: expected s1, s2, s3 or s4")]
pub struct UnknownStageKind(pub String);

impl std::str::FromStr for StageKind {
    type Err = UnknownStageKind;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [StageKind::S1, StageKind::S2, StageKind::S3, StageKind::S4]
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| UnknownStageKind(s.to_string()))
    }
}

impl StageKind {
    /// The models a stage of this kind trains (and writes resume checkpoints of): S1's model,
    /// S2's and S4's student, S3's teacher and student — in that order. The one rule the
    /// server's lease fence and the stage runner share.
    pub fn learners<'a>(self, teacher: &'a str, student: Option<&'a str>) -> Vec<&'a str> {
        match (self, student) {
            (StageKind::S1, _) | (_, None) => vec![teacher],
            (StageKind::S3, Some(s)) => vec![teacher, s],
            (_, Some(s)) => vec![s],
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            StageKind::S1 => "s1",
            StageKind::S2 => "s2",
            StageKind::S3 => "s3",
            StageKind::S4 => "s4",
        }
    }
}

/// One stage of a chain: its id (`s1:L`, `s2:L>B`, `s3:L<>B`, `s4:B>M`), kind and models.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StagePlan {
    pub id: String,
    pub kind: StageKind,
    /// The model trained from scratch (S1) or the teacher.
    pub teacher: String,
    /// The student (S2–S4); `None` for S1.
    pub student: Option<String>,
    /// Ids of the stages whose outputs this one consumes.
    pub depends_on: Vec<String>,
}

/// The chain's expansion (docs/architecture.md, "The stage plan"): `[L, B, M, S]` → s1:L,
/// s2:L>B, s3:L<>B, s4:B>M, s3:B<>M, s4:M>S, s3:M<>S. A one-model chain is just S1.
pub fn plan(chain: &[String]) -> Vec<StagePlan> {
    let Some(first) = chain.first() else {
        return vec![];
    };
    let mut stages = vec![StagePlan {
        id: format!("s1:{first}"),
        kind: StageKind::S1,
        teacher: first.clone(),
        student: None,
        depends_on: vec![],
    }];
    for (k, pair) in chain.windows(2).enumerate() {
        let (t, s) = (&pair[0], &pair[1]);
        let previous = stages.last().expect("s1 is there").id.clone();
        let (kind, id) = if k == 0 {
            (StageKind::S2, format!("s2:{t}>{s}"))
        } else {
            (StageKind::S4, format!("s4:{t}>{s}"))
        };
        stages.push(StagePlan {
            id: id.clone(),
            kind,
            teacher: t.clone(),
            student: Some(s.clone()),
            depends_on: vec![previous],
        });
        stages.push(StagePlan {
            id: format!("s3:{t}<>{s}"),
            kind: StageKind::S3,
            teacher: t.clone(),
            student: Some(s.clone()),
            depends_on: vec![id],
        });
    }
    stages
}

#[cfg(test)]
mod tests;
