//! Replies the server gives for people and tools to read, as both the server and the worker's
//! client (used by the CLI) compile them.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::lease::Checkpoint;
use crate::metric::Chart;
use crate::placement::{Need, WorkerFacts};
use crate::spec::{ChainSpec, StageKind};
use crate::stage::StageConfig;
use crate::status::{ChainStatus, StageStatus};

/// One metric key's series: parallel arrays, ordered by iteration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Series {
    pub iterations: Vec<i64>,
    pub values: Vec<f64>,
    /// Points stored for this key, before downsampling.
    pub total: usize,
    /// The dashboard chart it is drawn in, if any ([`crate::metric::chart_of`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chart: Option<Chart>,
}

/// `GET /api/v1/stages/{id}/metrics`: the stage's series by key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct MetricsReply {
    pub stage_id: String,
    pub series: BTreeMap<String, Series>,
}

/// A registered worker, as `GET /api/v1/workers` lists it (read straight from its row).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "sqlx", derive(sqlx::FromRow))]
pub struct Worker {
    pub id: String,
    pub name: String,
    /// The machine, as the worker described it at registration.
    pub host: Option<String>,
    pub cores: Option<i64>,
    pub memory_mib: Option<i64>,
    /// The worker's icod version.
    pub version: Option<String>,
    /// Its `icod worker --label`s: key → value, `""` for a bare label.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    #[cfg_attr(feature = "sqlx", sqlx(try_from = "crate::sql::JsonText"))]
    pub labels: BTreeMap<String, String>,
    /// Unix milliseconds.
    pub registered_at: i64,
    pub last_seen_at: i64,
}

impl Worker {
    /// What placement compares a stage's requirements with.
    pub fn facts(&self) -> WorkerFacts {
        WorkerFacts {
            cores: self.cores.and_then(|c| u64::try_from(c).ok()),
            memory_mib: self.memory_mib.and_then(|m| u64::try_from(m).ok()),
            labels: self.labels.clone(),
        }
    }
}

/// A chain as listed (read straight from its row).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "sqlx", derive(sqlx::FromRow))]
pub struct Chain {
    pub id: String,
    pub name: String,
    pub status: ChainStatus,
    pub created_at: i64,
    pub updated_at: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ChainDetail {
    #[serde(flatten)]
    pub chain: Chain,
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub spec: serde_json::Value,
    pub stages: Vec<Stage>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ChainPage {
    pub chains: Vec<Chain>,
    /// Pass as `cursor` to get the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// A stage of a chain, as the chain's detail lists it (read from its row; `depends_on` from
/// the stage's dependencies).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "sqlx", derive(sqlx::FromRow))]
pub struct Stage {
    pub id: String,
    pub chain_id: String,
    /// The plan's id, e.g. `s3:L<>B`.
    pub name: String,
    pub position: i64,
    pub kind: StageKind,
    pub teacher: String,
    pub student: Option<String>,
    /// Names of the stages this one consumes.
    #[cfg_attr(feature = "sqlx", sqlx(skip))]
    pub depends_on: Vec<String>,
    /// The resolved settings and specs the worker runs with.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    #[cfg_attr(feature = "sqlx", sqlx(try_from = "crate::sql::JsonText"))]
    pub config: serde_json::Value,
    pub status: StageStatus,
    /// Leases granted so far (the current or last attempt's number).
    pub attempt: i64,
    /// Attempts used up by failures.
    pub failures: i64,
    pub max_attempts: i64,
    pub not_before: i64,
    pub current_lease: Option<String>,
    pub last_error: Option<String>,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    /// See `store::cache`; absent until the stage is ready, or when it is not cacheable.
    pub cache_key: Option<String>,
    /// Set when the stage succeeded from the cache: the stage that produced the outputs it
    /// reuses (its checkpoints are this stage's outputs).
    pub cached_from: Option<String>,
    /// What the worker running it must have (the spec's `[placement]`); empty: any worker.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[cfg_attr(feature = "sqlx", sqlx(try_from = "crate::sql::JsonText"))]
    pub requires: Vec<Need>,
    /// Why a queued stage is not granted though it could run: no registered worker meets
    /// `requires` (says which requirement each worker lacks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "sqlx", sqlx(skip))]
    pub waiting: Option<String>,
    /// The evaluation jobs of the stage's validation points (`crate::evaluation`), in the
    /// order they were queued; a stage whose training has ended is not finished until they are.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[cfg_attr(feature = "sqlx", sqlx(skip))]
    pub evaluations: Vec<StageEvaluation>,
}

/// One evaluation job of a stage: a candidate checkpoint scored on one split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StageEvaluation {
    pub id: String,
    pub model: String,
    pub iteration: i64,
    pub split: String,
    /// The candidate checkpoint's sha256 (its blob; the stage's best checkpoint, if chosen).
    pub sha256: String,
    pub status: crate::status::EvaluationStatus,
    /// The worker running it, or that ran it.
    pub worker_id: Option<String>,
    /// That worker's name.
    pub worker: Option<String>,
    /// The training attempt whose candidate it scores.
    pub attempt: i64,
    /// Its SR and SPL, once done.
    pub sr: Option<f64>,
    pub spl: Option<f64>,
    pub last_error: Option<String>,
    /// The evaluation whose scores it took, when its candidate's blob had already been scored
    /// on this split with the same data and settings (no worker ran it).
    #[serde(default)]
    pub reused_from: Option<String>,
    /// Why it is still queued when its stage needs workers with particular capabilities
    /// (`[placement]`) and none of them is free to take it; absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub waiting: Option<String>,
}

impl ChainDetail {
    /// The chain's stored spec, typed.
    pub fn chain_spec(&self) -> Result<ChainSpec, serde_json::Error> {
        serde_json::from_value(self.spec.clone())
    }
}

impl Stage {
    /// The stage's stored config, typed: what its worker runs with.
    pub fn stage_config(&self) -> Result<StageConfig, serde_json::Error> {
        serde_json::from_value(self.config.clone())
    }
}

/// What registration answers: the new worker and its key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Registered {
    #[serde(flatten)]
    pub worker: Worker,
    /// The worker's key, sent back as the `Icod-Worker-Key` header with the lease poll and every
    /// lease verb: a lease answers only to the worker it was granted to, even among workers
    /// sharing one token. Shown only here; the server keeps its sha256.
    pub key: String,
}

/// One validation's scores (fractions, metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Scores {
    pub sr: f64,
    pub spl: f64,
    pub ne: f64,
    pub osr: f64,
    pub tl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
}

/// A model's row of a chain's report: the checkpoint the chain hands on for it, its
/// architecture, what its worker measured, and the validation that checkpoint was picked by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ModelRow {
    pub model: String,
    /// The stage (plan id) whose output this row describes.
    pub stage: String,
    pub checkpoint: Checkpoint,
    pub text_layers: Option<u64>,
    pub pano_layers: Option<u64>,
    pub cross_layers: Option<u64>,
    pub hidden: Option<u64>,
    pub heads: Option<u64>,
    pub params_m: Option<f64>,
    pub gflops: Option<f64>,
    /// Decision steps per second at batch 1, on the worker that ran the stage.
    pub fps: Option<f64>,
    pub val_seen: Option<Scores>,
    pub val_unseen: Option<Scores>,
}

/// One model of an S3, before and after it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BeforeAfter {
    pub model: String,
    pub before_seen: Option<Scores>,
    pub before_unseen: Option<Scores>,
    pub after_seen: Option<Scores>,
    pub after_unseen: Option<Scores>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct S3Row {
    pub stage: String,
    pub models: Vec<BeforeAfter>,
}

/// A chain's report tables, computed by the server from its records.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ChainReport {
    /// In chain order; a model no stage has output yet is absent.
    pub models: Vec<ModelRow>,
    /// Succeeded S3 stages, in chain order.
    pub s3: Vec<S3Row>,
}

/// `GET /api/v1/chains/{id}`: a chain with its report tables (the models table and each S3's
/// before and after), as `icod report` and the dashboard show them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ChainWithReport {
    #[serde(flatten)]
    pub detail: ChainDetail,
    pub report: ChainReport,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_metrics_reply_round_trips_through_json() {
        let mut series = BTreeMap::new();
        series.insert(
            "val_unseen/sr".to_string(),
            Series {
                iterations: vec![0, 50, 100],
                values: vec![0.0, 0.25, 0.5],
                total: 3,
                chart: Some(Chart::Validation),
            },
        );
        let reply = MetricsReply {
            stage_id: "st".into(),
            series,
        };
        let json = serde_json::to_string(&reply).unwrap();
        assert_eq!(serde_json::from_str::<MetricsReply>(&json).unwrap(), reply);
    }

    #[test]
    fn a_chain_detail_round_trips_with_the_chain_flattened() {
        let stage = Stage {
            id: "st".into(),
            chain_id: "ch".into(),
            name: "s2:L>B".into(),
            position: 1,
            kind: StageKind::S2,
            teacher: "L".into(),
            student: Some("B".into()),
            depends_on: vec!["s1:L".into()],
            config: serde_json::json!({"settings": {"iterations": 350}}),
            status: StageStatus::Queued,
            attempt: 0,
            failures: 0,
            max_attempts: 3,
            not_before: 0,
            current_lease: None,
            last_error: None,
            started_at: None,
            finished_at: None,
            cache_key: None,
            cached_from: None,
            requires: vec![],
            waiting: None,
            evaluations: vec![StageEvaluation {
                id: "ev".into(),
                model: "B".into(),
                iteration: 50,
                split: "val_unseen".into(),
                sha256: "ab".repeat(32),
                status: crate::status::EvaluationStatus::Done,
                worker_id: Some("w".into()),
                worker: Some("lab-2".into()),
                attempt: 1,
                sr: Some(0.5),
                spl: Some(0.25),
                last_error: None,
                reused_from: None,
                waiting: None,
            }],
        };
        let detail = ChainDetail {
            chain: Chain {
                id: "ch".into(),
                name: "demo".into(),
                status: ChainStatus::Running,
                created_at: 1,
                updated_at: 2,
            },
            spec: serde_json::json!({"chain": ["L", "B"]}),
            stages: vec![stage],
        };
        let json = serde_json::to_value(&detail).unwrap();
        assert_eq!(
            json["name"], "demo",
            "the chain's fields sit at the top level"
        );
        assert_eq!(serde_json::from_value::<ChainDetail>(json).unwrap(), detail);
    }
}
