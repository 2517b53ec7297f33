//! Placement by capability (issue 19): what a stage needs of the worker that runs it.
//!
//! A worker describes itself when it registers: its cores and memory, the device it trains on
//! (`cpu`: icod trains with candle on the CPU), and free-form labels given to `icod worker
//! --label` as `key=value` or a bare `key`. A spec's `[placement]` table asks for such facts
//! per stage kind and per model:
//!
//! ```toml
//! [placement]
//! s1 = { cores = ">=8" }                 # every S1 of the chain
//! models.L = { label = "big" }           # every stage that loads L (S1, S2 and S3 of L)
//! models.S = { rack = "b", memory_mib = ">=16000" }
//! ```
//!
//! A stage needs the union of its kind's requirements and those of every model it loads (S1
//! its model, S2–S4 teacher and student). Requirements never change what a stage computes, so
//! they are kept out of the stage's config and its cache key.
//!
//! What a requirement means:
//! - `label = "big"` (or a list, `label = ["big", "fast"]`): the worker has each bare label.
//! - `cores`, `memory_mib`: the worker's registered numbers, compared as a number: `8` or `"8"`
//!   is `= 8`; `">=8"`, `">8"`, `"<=8"`, `"<8"`, `"!=8"` compare.
//! - `device`: `"cpu"` (every icod worker) or another device no icod worker has.
//! - any other key: the worker's label of that key, compared as text (`rack = "b"`), or as a
//!   number when the requirement has a comparison (`gpu_mem = ">=24"`).

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

/// The `[placement]` table of a chain spec.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Placement {
    #[serde(default, skip_serializing_if = "Requirements::is_empty")]
    pub s1: Requirements,
    #[serde(default, skip_serializing_if = "Requirements::is_empty")]
    pub s2: Requirements,
    #[serde(default, skip_serializing_if = "Requirements::is_empty")]
    pub s3: Requirements,
    #[serde(default, skip_serializing_if = "Requirements::is_empty")]
    pub s4: Requirements,
    /// By model name: what every stage loading that model needs.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub models: BTreeMap<String, Requirements>,
}

/// Requirements by key, as written in the spec.
pub type Requirements = BTreeMap<String, Wanted>;

/// One requirement's value as the spec writes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Wanted {
    Number(u64),
    Text(String),
    Labels(Vec<String>),
}

/// A compiled requirement: `key op value`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Need {
    pub key: String,
    pub op: Op,
    pub value: String,
}

/// How a worker's fact is compared with a [`Need`]'s value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Op {
    /// The worker has the bare label `value` (`key` is `label`).
    Has,
    /// Equal as text.
    Is,
    /// Numeric comparisons.
    Eq,
    Ne,
    Ge,
    Gt,
    Le,
    Lt,
}

/// What a worker offers, as it registered.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WorkerFacts {
    pub cores: Option<u64>,
    pub memory_mib: Option<u64>,
    /// `key=value` labels; a bare label has the value `""`.
    pub labels: BTreeMap<String, String>,
}

/// The device every icod worker trains on.
pub const DEVICE: &str = "cpu";

/// Keys a requirement may use without a label of that name: the registered numbers, the
/// device, and `label` for bare labels.
const NUMERIC_FACTS: [&str; 2] = ["cores", "memory_mib"];

/// A requirement or a label that cannot be read: which key and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {message}")]
pub struct PlacementError {
    pub key: String,
    pub message: String,
}

fn error(key: &str, message: impl Into<String>) -> PlacementError {
    PlacementError {
        key: key.to_string(),
        message: message.into(),
    }
}

/// Label keys and bare labels: 1-64 letters, digits, `-`, `_`, `.`, `/`.
pub fn valid_label_key(s: &str) -> bool {
    (1..=64).contains(&s.len())
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'/'))
}

/// Label values: up to 128 characters without control characters or spaces at the ends.
fn valid_label_value(s: &str) -> bool {
    s.len() <= 128 && s.trim() == s && !s.chars().any(char::is_control)
}

/// Labels as people write them (`icod worker --label`): `key=value`, a bare label as `key`, in
/// key order.
pub fn label_texts(labels: &BTreeMap<String, String>) -> Vec<String> {
    labels
        .iter()
        .map(|(k, v)| {
            if v.is_empty() {
                k.clone()
            } else {
                format!("{k}={v}")
            }
        })
        .collect()
}

/// Parses one `--label` argument: `key=value` or a bare `key`.
pub fn parse_label(arg: &str) -> Result<(String, String), PlacementError> {
    let (key, value) = arg.split_once('=').unwrap_or((arg, ""));
    check_label(key, value)?;
    Ok((key.to_string(), value.to_string()))
}

/// A label a worker may register: its key is a label name and not a fact the worker reports
/// itself; its value is short and unpadded.
pub fn check_label(key: &str, value: &str) -> Result<(), PlacementError> {
    if !valid_label_key(key) {
        return Err(error(
            key,
            "a label is KEY or KEY=VALUE, KEY 1-64 letters, digits, '-', '_', '.' or '/'",
        ));
    }
    if !valid_label_value(value) {
        return Err(error(
            key,
            "a label's value is at most 128 characters, no control characters, not padded",
        ));
    }
    if key == "label" || key == "device" || NUMERIC_FACTS.contains(&key) {
        return Err(error(
            key,
            "is a fact the worker reports itself, not a label (its cores and memory are \
             registered as numbers)",
        ));
    }
    Ok(())
}

/// Splits `">=8"` into the comparison and the number; `None` for a plain value.
fn comparison(text: &str) -> Option<(Op, &str)> {
    let text = text.trim();
    for (prefix, op) in [
        (">=", Op::Ge),
        ("<=", Op::Le),
        ("!=", Op::Ne),
        ("==", Op::Eq),
        (">", Op::Gt),
        ("<", Op::Lt),
        ("=", Op::Eq),
    ] {
        if let Some(rest) = text.strip_prefix(prefix) {
            return Some((op, rest.trim()));
        }
    }
    None
}

fn number(key: &str, text: &str) -> Result<u64, PlacementError> {
    text.parse::<u64>().map_err(|_| {
        error(
            key,
            format!("{text:?} is not a whole number (write e.g. \">=8\" or 8)"),
        )
    })
}

/// Compiles one table of requirements, in key order.
pub fn compile(requirements: &Requirements) -> Result<Vec<Need>, PlacementError> {
    let mut needs = Vec::new();
    for (key, wanted) in requirements {
        if !valid_label_key(key) {
            return Err(error(
                key,
                "keys are 1-64 letters, digits, '-', '_', '.' or '/'",
            ));
        }
        let need = |op, value: String| Need {
            key: key.clone(),
            op,
            value,
        };
        match (key.as_str(), wanted) {
            ("label", Wanted::Text(l)) => {
                if !valid_label_key(l) {
                    return Err(error(key, format!("{l:?} is not a label name")));
                }
                needs.push(need(Op::Has, l.clone()));
            }
            ("label", Wanted::Labels(ls)) => {
                if ls.is_empty() {
                    return Err(error(key, "names no label"));
                }
                for l in ls {
                    if !valid_label_key(l) {
                        return Err(error(key, format!("{l:?} is not a label name")));
                    }
                    needs.push(need(Op::Has, l.clone()));
                }
            }
            ("label", Wanted::Number(_)) => {
                return Err(error(key, "names labels: a string or a list of strings"))
            }
            (_, Wanted::Labels(_)) => {
                return Err(error(key, "only `label` takes a list"));
            }
            (_, Wanted::Number(n)) => needs.push(need(Op::Eq, n.to_string())),
            (_, Wanted::Text(t)) => match comparison(t) {
                Some((op, rest)) => needs.push(need(op, number(key, rest)?.to_string())),
                None if NUMERIC_FACTS.contains(&key.as_str()) => {
                    needs.push(need(Op::Eq, number(key, t)?.to_string()))
                }
                None => {
                    if !valid_label_value(t) {
                        return Err(error(key, format!("{t:?} is not a label value")));
                    }
                    needs.push(need(Op::Is, t.clone()));
                }
            },
        }
    }
    Ok(needs)
}

impl Placement {
    pub fn is_empty(&self) -> bool {
        *self == Placement::default()
    }

    /// Checks every table: requirement syntax, and that `models.X` names a model of `models`.
    /// The error's key is the field's path under `placement.`.
    pub fn validate(&self, models: &[&str]) -> Result<(), PlacementError> {
        for (kind, table) in [
            ("s1", &self.s1),
            ("s2", &self.s2),
            ("s3", &self.s3),
            ("s4", &self.s4),
        ] {
            compile(table).map_err(|e| error(&format!("{kind}.{}", e.key), e.message))?;
        }
        for (model, table) in &self.models {
            if !models.contains(&model.as_str()) {
                return Err(error(
                    &format!("models.{model}"),
                    format!(
                        "names no model of [models] (defined: {})",
                        models.join(", ")
                    ),
                ));
            }
            compile(table).map_err(|e| error(&format!("models.{model}.{}", e.key), e.message))?;
        }
        Ok(())
    }

    /// What a stage of `kind` loading `models` needs: its kind's requirements, then each
    /// model's, without repeats.
    pub fn for_stage(
        &self,
        kind: crate::spec::StageKind,
        models: &[&str],
    ) -> Result<Vec<Need>, PlacementError> {
        use crate::spec::StageKind;
        let table = match kind {
            StageKind::S1 => &self.s1,
            StageKind::S2 => &self.s2,
            StageKind::S3 => &self.s3,
            StageKind::S4 => &self.s4,
        };
        let mut needs = compile(table)?;
        for m in models {
            if let Some(t) = self.models.get(*m) {
                for n in compile(t)? {
                    if !needs.contains(&n) {
                        needs.push(n);
                    }
                }
            }
        }
        Ok(needs)
    }
}

impl fmt::Display for Need {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let op = match self.op {
            Op::Has => return write!(f, "label {}", self.value),
            Op::Is | Op::Eq => "=",
            Op::Ne => "!=",
            Op::Ge => ">=",
            Op::Gt => ">",
            Op::Le => "<=",
            Op::Lt => "<",
        };
        write!(f, "{} {op} {}", self.key, self.value)
    }
}

impl Need {
    /// Whether `worker` meets this requirement.
    pub fn met_by(&self, worker: &WorkerFacts) -> bool {
        let fact: Option<String> = match self.key.as_str() {
            "label" => return worker.labels.get(&self.value).is_some_and(|v| v.is_empty()),
            "device" => Some(DEVICE.to_string()),
            "cores" => worker.cores.map(|c| c.to_string()),
            "memory_mib" => worker.memory_mib.map(|m| m.to_string()),
            key => worker.labels.get(key).cloned(),
        };
        let Some(fact) = fact else {
            return false;
        };
        if self.op == Op::Is {
            return fact == self.value;
        }
        let (Ok(have), Ok(want)) = (fact.parse::<u64>(), self.value.parse::<u64>()) else {
            return false;
        };
        match self.op {
            Op::Eq => have == want,
            Op::Ne => have != want,
            Op::Ge => have >= want,
            Op::Gt => have > want,
            Op::Le => have <= want,
            Op::Lt => have < want,
            Op::Has | Op::Is => unreachable!("handled above"),
        }
    }
}

/// The requirements of `needs` that `worker` does not meet (empty: it may run the stage).
pub fn unmet<'a>(needs: &'a [Need], worker: &WorkerFacts) -> Vec<&'a Need> {
    needs.iter().filter(|n| !n.met_by(worker)).collect()
}

/// `needs` as the reasons write them: "cores >= 4, label big".
fn listed(needs: &[Need]) -> String {
    needs
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(", ")
}

/// Why a stage needing `needs` waits, given the workers there are; `None` when one of them
/// meets every requirement.
pub fn waiting_reason(needs: &[Need], workers: &[(String, WorkerFacts)]) -> Option<String> {
    if needs.is_empty() || workers.iter().any(|(_, w)| unmet(needs, w).is_empty()) {
        return None;
    }
    let wanted = listed(needs);
    if workers.is_empty() {
        return Some(format!(
            "waiting for a worker with {wanted}: no worker is registered"
        ));
    }
    let why: Vec<String> = workers
        .iter()
        .take(5)
        .map(|(name, w)| {
            let missing = unmet(needs, w)
                .iter()
                .map(|n| n.to_string())
                .collect::<Vec<_>>()
                .join(", ");
            format!("{name} lacks {missing}")
        })
        .collect();
    Some(format!(
        "waiting for a worker with {wanted}: no registered worker matches ({}{})",
        why.join("; "),
        if workers.len() > 5 { "; …" } else { "" }
    ))
}

/// Why a queued evaluation of a stage needing `needs` waits, given the workers there are, each
/// with what it is running (`None`: idle): no registered worker meets the needs (as for a stage,
/// [`waiting_reason`]), or each one that does is busy. `None` when one that does is idle, or
/// the stage needs nothing.
pub fn evaluation_waiting_reason(
    needs: &[Need],
    workers: &[(String, WorkerFacts, Option<String>)],
) -> Option<String> {
    if needs.is_empty() {
        return None;
    }
    let able: Vec<_> = workers
        .iter()
        .filter(|(_, w, _)| unmet(needs, w).is_empty())
        .collect();
    if able.is_empty() {
        let registered: Vec<(String, WorkerFacts)> = workers
            .iter()
            .map(|(name, w, _)| (name.clone(), w.clone()))
            .collect();
        return waiting_reason(needs, &registered);
    }
    if able.iter().any(|(_, _, running)| running.is_none()) {
        return None;
    }
    let wanted = listed(needs);
    let busy: Vec<String> = able
        .iter()
        .take(5)
        .map(|(name, _, running)| format!("{name} is running {}", running.as_deref().unwrap_or("")))
        .collect();
    Some(format!(
        "waiting for an idle worker with {wanted}: {}{}",
        busy.join("; "),
        if able.len() > 5 { "; …" } else { "" }
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::StageKind;

    fn table(toml_text: &str) -> Placement {
        toml::from_str(toml_text).unwrap()
    }

    fn worker(cores: u64, labels: &[&str]) -> WorkerFacts {
        WorkerFacts {
            cores: Some(cores),
            memory_mib: Some(8192),
            labels: labels.iter().map(|l| parse_label(l).unwrap()).collect(),
        }
    }

    #[test]
    fn requirements_compile_and_match_as_documented() {
        let p = table(
            r#"
            s1 = { cores = ">=8", device = "cpu" }
            models.L = { label = ["big", "fast"], rack = "b", gpu_mem = ">24" }
            "#,
        );
        let needs = p.for_stage(StageKind::S1, &["L"]).unwrap();
        let shown: Vec<String> = needs.iter().map(|n| n.to_string()).collect();
        assert_eq!(
            shown,
            [
                "cores >= 8",
                "device = cpu",
                "gpu_mem > 24",
                "label big",
                "label fast",
                "rack = b"
            ]
        );
        let good = worker(8, &["big", "fast", "rack=b", "gpu_mem=32"]);
        assert!(unmet(&needs, &good).is_empty());
        let small = worker(2, &["big", "fast", "rack=b", "gpu_mem=32"]);
        assert_eq!(unmet(&needs, &small), vec![&needs[0]]);
        // A label with a value is not the bare label; a value is compared as a number only
        // when the requirement compares.
        let valued = worker(16, &["big=yes", "fast", "rack=b", "gpu_mem=24"]);
        let missing: Vec<String> = unmet(&needs, &valued)
            .iter()
            .map(|n| n.to_string())
            .collect();
        assert_eq!(missing, ["gpu_mem > 24", "label big"]);
        // S2 of M and S needs nothing: the table of L and of S1 do not apply.
        assert!(p.for_stage(StageKind::S2, &["M", "S"]).unwrap().is_empty());
        // `cores = 8` and `cores = "8"` are both equality.
        for t in ["s1 = { cores = 8 }", "s1 = { cores = \"8\" }"] {
            let n = table(t).for_stage(StageKind::S1, &[]).unwrap();
            assert!(unmet(&n, &worker(8, &[])).is_empty());
            assert_eq!(unmet(&n, &worker(16, &[])).len(), 1);
        }
        // No icod worker trains on CUDA; a worker without a registered core count has none.
        let cuda = table("s1 = { device = \"cuda\" }")
            .for_stage(StageKind::S1, &[])
            .unwrap();
        assert_eq!(unmet(&cuda, &worker(64, &[])).len(), 1);
        let unknown = WorkerFacts::default();
        assert_eq!(unmet(&needs[..1], &unknown).len(), 1);
    }

    #[test]
    fn bad_requirements_and_labels_name_the_key() {
        let check = |t: &str| table(t).validate(&["L", "S"]).unwrap_err().to_string();
        assert_eq!(
            check("s1 = { cores = \">=eight\" }"),
            "s1.cores: \"eight\" is not a whole number (write e.g. \">=8\" or 8)"
        );
        assert_eq!(
            check("models.X = { label = \"big\" }"),
            "models.X: names no model of [models] (defined: L, S)"
        );
        assert_eq!(
            check("s2 = { rack = [\"a\"] }"),
            "s2.rack: only `label` takes a list"
        );
        assert_eq!(
            check("models.S = { label = \"no spaces\" }"),
            "models.S.label: \"no spaces\" is not a label name"
        );
        assert!(toml::from_str::<Placement>("s5 = { cores = 1 }").is_err());
        assert_eq!(
            parse_label("cores=64").unwrap_err().key,
            "cores",
            "a worker cannot claim its cores by label"
        );
        assert!(parse_label("has space=1").is_err());
        assert_eq!(parse_label("big").unwrap(), ("big".into(), "".into()));
        assert_eq!(parse_label("rack=b").unwrap(), ("rack".into(), "b".into()));
        let labels = ["rack=b", "big"].map(|l| parse_label(l).unwrap()).into();
        assert_eq!(
            label_texts(&labels),
            ["big", "rack=b"],
            "what was parsed, in key order"
        );
    }

    #[test]
    fn the_waiting_reason_names_the_requirement_and_each_worker_lacking() {
        let needs = table("s1 = { label = \"big\" }")
            .for_stage(StageKind::S1, &[])
            .unwrap();
        assert_eq!(
            waiting_reason(&needs, &[]).unwrap(),
            "waiting for a worker with label big: no worker is registered"
        );
        let workers = vec![("w1".to_string(), worker(2, &["rack=b"]))];
        assert_eq!(
            waiting_reason(&needs, &workers).unwrap(),
            "waiting for a worker with label big: no registered worker matches (w1 lacks label big)"
        );
        let mut more = workers.clone();
        more.push(("w2".to_string(), worker(2, &["big"])));
        assert_eq!(waiting_reason(&needs, &more), None);
        assert_eq!(waiting_reason(&[], &workers), None);
    }

    #[test]
    fn an_evaluation_waits_while_every_worker_able_to_take_it_is_busy() {
        let needs = table("s1 = { label = \"big\" }")
            .for_stage(StageKind::S1, &[])
            .unwrap();
        let small = ("small".to_string(), worker(2, &[]), None);
        let busy = (
            "big-1".to_string(),
            worker(8, &["big"]),
            Some("s1:L".to_string()),
        );
        assert_eq!(
            evaluation_waiting_reason(&needs, std::slice::from_ref(&small)).unwrap(),
            "waiting for a worker with label big: no registered worker matches (small lacks label big)"
        );
        assert_eq!(
            evaluation_waiting_reason(&needs, &[small.clone(), busy.clone()]).unwrap(),
            "waiting for an idle worker with label big: big-1 is running s1:L"
        );
        let idle = ("big-2".to_string(), worker(8, &["big"]), None);
        assert_eq!(
            evaluation_waiting_reason(&needs, &[small, busy.clone(), idle]),
            None
        );
        assert_eq!(evaluation_waiting_reason(&[], &[busy]), None);
    }
}
