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
}
