//! Replies the server gives for people and tools to read, as both the server and the worker's
//! client (used by the CLI) compile them.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// One metric key's series: parallel arrays, ordered by iteration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Series {
    pub iterations: Vec<i64>,
    pub values: Vec<f64>,
    /// Points stored for this key, before downsampling.
    pub total: usize,
}

/// `GET /api/v1/stages/{id}/metrics`: the stage's series by key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct MetricsReply {
    pub stage_id: String,
    pub series: BTreeMap<String, Series>,
}

/// A registered worker, as `GET /api/v1/workers` lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Worker {
    pub id: String,
    pub name: String,
    /// The machine, as the worker described it at registration.
    pub host: Option<String>,
    pub cores: Option<i64>,
    pub memory_mib: Option<i64>,
    /// The worker's icod version.
    pub version: Option<String>,
    /// Unix milliseconds.
    pub registered_at: i64,
    pub last_seen_at: i64,
}

/// A chain as listed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Chain {
    pub id: String,
    pub name: String,
    pub status: String,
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

/// A stage of a chain, as the chain's detail lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Stage {
    pub id: String,
    pub chain_id: String,
    /// The plan's id, e.g. `s3:L<>B`.
    pub name: String,
    pub position: i64,
    pub kind: String,
    pub teacher: String,
    pub student: Option<String>,
    /// Names of the stages this one consumes.
    pub depends_on: Vec<String>,
    /// The resolved settings and specs the worker runs with.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub config: serde_json::Value,
    pub status: String,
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
            kind: "s2".into(),
            teacher: "L".into(),
            student: Some("B".into()),
            depends_on: vec!["s1:L".into()],
            config: serde_json::json!({"settings": {"iterations": 350}}),
            status: "queued".into(),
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
        };
        let detail = ChainDetail {
            chain: Chain {
                id: "ch".into(),
                name: "demo".into(),
                status: "running".into(),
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
