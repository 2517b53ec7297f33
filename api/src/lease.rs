//! The lease protocol between the server and its workers, as both compile it: the grant a
//! worker receives, the checkpoints it names, the heartbeat's and the outcome's replies, and
//! the metric points a runner sends. The server keeps its database rows private and converts
//! them into these; the worker reads these directly, so a field added here reaches both.

use serde::{Deserialize, Serialize};

use crate::status::StageStatus;

use crate::checkpoint::CheckpointKind;
use crate::spec::StageKind;

/// A checkpoint's metadata; its bytes are at `/api/v1/checkpoints/{id}/blob`. The server reads
/// it straight from its `checkpoints` rows (`sqlx::FromRow` behind the `sqlx` feature).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "sqlx", derive(sqlx::FromRow))]
pub struct Checkpoint {
    pub id: String,
    pub stage_id: String,
    pub lease_id: String,
    pub attempt: i64,
    /// `resume` (to continue a stage), `best` (by the stage's validation score), `last`.
    pub kind: CheckpointKind,
    pub model: String,
    pub sha256: String,
    pub size: i64,
    pub created_at: i64,
    /// The training iteration it was written at (0 = before training); `None` for checkpoints
    /// stored before the server recorded it, or uploaded without it.
    #[serde(default)]
    pub iteration: Option<i64>,
}

/// A granted lease and everything the worker needs to run its stage.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Grant {
    pub lease_id: String,
    pub stage_id: String,
    pub chain_id: String,
    /// The plan's id, e.g. `s2:L>B`.
    pub stage: String,
    #[cfg_attr(feature = "openapi", schema(value_type = String))]
    pub kind: StageKind,
    pub teacher: String,
    pub student: Option<String>,
    pub attempt: i64,
    /// Unix milliseconds.
    pub expires_at: i64,
    pub heartbeat_ms: i64,
    /// An [`crate::stage::StageConfig`], parsed by the worker (a bad one fails the stage).
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub config: serde_json::Value,
    /// The dependencies' outputs: per dependency and model, the `best` checkpoint of its
    /// successful attempt, or its `last` when it kept no best.
    pub inputs: Vec<Checkpoint>,
    /// The iteration this attempt continues from; `None` when it starts afresh.
    pub resume_iteration: Option<i64>,
    /// What it continues from: per learning model, its resume checkpoint of
    /// `resume_iteration` and the newest best checkpoint written up to that iteration.
    pub resume: Vec<Checkpoint>,
    /// The weights the models new in this stage start from (`models.X.init`): S1's model,
    /// S2/S4's student. Empty when they start from their seed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub init: Vec<InitWeights>,
}

/// Weights a model starts from, as the server resolved a spec's `init` id: a checkpoint it
/// stores (of an earlier chain, say) or weights uploaded to `POST /api/v1/weights`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct InitWeights {
    pub model: String,
    /// The checkpoint's or the upload's id (the spec's `init`).
    pub id: String,
    pub sha256: String,
    pub size: i64,
    /// Where the bytes are: `/api/v1/checkpoints/{id}/blob` or `/api/v1/weights/{id}/blob`.
    pub blob: String,
}

/// Weights uploaded to the server to start a model from (`POST /api/v1/weights`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "sqlx", derive(sqlx::FromRow))]
pub struct Weights {
    pub id: String,
    /// The file name it was uploaded under, for people.
    pub name: String,
    pub sha256: String,
    pub size: i64,
    pub created_at: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HeartbeatReply {
    /// Stop now: the chain or stage was canceled. The lease has ended.
    pub cancel: bool,
    pub expires_at: Option<i64>,
}

/// The outcome of the worker's `complete` or `fail`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StageOutcome {
    pub stage_id: String,
    /// The stage's status afterwards (`succeeded`, `queued` for a retry, `failed`).
    pub status: StageStatus,
    /// For a retry: not granted before this time.
    pub not_before: Option<i64>,
}

/// One metric point as a runner sends it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Point {
    #[cfg_attr(feature = "openapi", schema(minimum = 0))]
    pub iteration: i64,
    /// 1-128 letters, digits or `_ . / - :`.
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 128,
            pattern = "^[A-Za-z0-9_./:-]{1,128}$"
        )
    )]
    pub key: String,
    /// Finite (JSON has no NaN or infinity anyway).
    pub value: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The JSON the server writes for a grant (field names, the kinds as lowercase strings) is
    /// what the worker reads back, every field intact.
    #[test]
    fn a_grant_round_trips_through_the_servers_json() {
        let checkpoint = |kind, model: &str| Checkpoint {
            id: format!("c-{model}"),
            stage_id: "st".into(),
            lease_id: "le".into(),
            attempt: 2,
            kind,
            model: model.into(),
            sha256: "ab".repeat(32),
            size: 1234,
            created_at: 1_700_000_000_000,
            iteration: Some(40),
        };
        let grant = Grant {
            lease_id: "le".into(),
            stage_id: "st".into(),
            chain_id: "ch".into(),
            stage: "s2:L>B".into(),
            kind: StageKind::S2,
            teacher: "L".into(),
            student: Some("B".into()),
            attempt: 3,
            expires_at: 1_700_000_060_000,
            heartbeat_ms: 10_000,
            config: serde_json::json!({"settings": {"iterations": 10}}),
            inputs: vec![checkpoint(CheckpointKind::Best, "L")],
            resume_iteration: Some(40),
            resume: vec![
                checkpoint(CheckpointKind::Resume, "B"),
                checkpoint(CheckpointKind::Best, "B"),
            ],
            init: vec![InitWeights {
                model: "B".into(),
                id: "w".into(),
                sha256: "cd".repeat(32),
                size: 99,
                blob: "/api/v1/weights/w/blob".into(),
            }],
        };
        let json = serde_json::to_value(&grant).unwrap();
        assert_eq!(json["kind"], "s2");
        assert_eq!(json["resume"][0]["kind"], "resume");
        let back: Grant = serde_json::from_value(json).unwrap();
        assert_eq!(back.kind, grant.kind);
        assert_eq!(back.inputs, grant.inputs);
        assert_eq!(back.resume, grant.resume);
        assert_eq!(back.config, grant.config);
        assert_eq!(back.resume_iteration, Some(40));
        assert_eq!(back.init, grant.init);
        // A grant without initial weights leaves the field out, and reads back empty.
        let plain = Grant {
            init: Vec::new(),
            ..grant
        };
        let json = serde_json::to_value(&plain).unwrap();
        assert!(json.get("init").is_none());
        assert!(serde_json::from_value::<Grant>(json)
            .unwrap()
            .init
            .is_empty());
    }

    #[test]
    fn a_point_with_an_unknown_field_is_refused() {
        let err =
            serde_json::from_str::<Point>(r#"{"iteration":1,"key":"loss","value":0.5,"x":1}"#)
                .unwrap_err();
        assert!(err.to_string().contains("unknown field `x`"), "{err}");
    }
}
