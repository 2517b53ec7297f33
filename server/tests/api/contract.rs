//! The wire contract is `icod-api`'s types, compiled by the server, the worker and the CLI
//! (issue 16): every reply the server gives along a stage's life parses into its type there,
//! and writes back to the very JSON the server sent, so no field is lost or renamed on either
//! side. The grant's `config` parses as the `StageConfig` a worker runs with.

use icod_api::lease::{Checkpoint, Grant, HeartbeatReply, StageOutcome};
use icod_api::stage::StageConfig;
use icod_api::status::{ChainStatus, StageStatus};
use icod_api::views::{ChainPage, ChainWithReport, MetricsReply, Registered, Worker};
use reqwest::StatusCode;
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::{json, Value};

use crate::helpers::*;

/// Parses `body` as `T` and checks that `T` writes it back unchanged.
fn round_trip<T: DeserializeOwned + Serialize>(what: &str, body: &Value) -> T {
    let parsed: T = serde_json::from_value(body.clone())
        .unwrap_or_else(|e| panic!("{what} does not parse as its icod-api type: {e}\n{body}"));
    assert_eq!(
        &serde_json::to_value(&parsed).unwrap(),
        body,
        "{what}: the icod-api type does not write back what the server sent"
    );
    parsed
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_reply_of_a_stage_s_life_round_trips_through_the_contract_types() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let body = json!({"name": "w1", "host": "lab-1", "cores": 2, "memory_mib": 24576});
    let r = app.register_as(&wt, body).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let me: Registered = round_trip("the registration", &r.body);

    app.submit(spec("contract", &["L", "B"])).await;
    let grant = app.lease(&wt, &me.worker.id, 1).await.expect("a grant");
    let grant: Grant = round_trip("the grant", &grant);
    let config: StageConfig = serde_json::from_value(grant.config.clone())
        .expect("the stored stage config is the worker's StageConfig");
    assert!(config.kd.is_none(), "S1 has no [kd]");
    let lease = &grant.lease_id;

    let r = app
        .post_empty(&format!("/api/v1/leases/{lease}/heartbeat"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let beat: HeartbeatReply = round_trip("the heartbeat", &r.body);
    assert!(!beat.cancel);

    let points = json!({"points": [
        {"iteration": 1, "key": "loss", "value": 2.5},
        {"iteration": 1, "key": "val_unseen/sr", "value": 0.25},
    ]});
    let r = app
        .post(&format!("/api/v1/leases/{lease}/metrics"), &wt, points)
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let bytes = b"a checkpoint".to_vec();
    let r = app
        .put_checkpoint(&wt, lease, "best", "L", &sha256_hex(&bytes), bytes)
        .await;
    assert!(r.status.is_success(), "{:?}", r.body);
    let checkpoint: Checkpoint = round_trip("a checkpoint", &r.body);
    assert_eq!(
        (checkpoint.model.as_str(), checkpoint.iteration),
        ("L", Some(1))
    );

    let r = app
        .post_empty(&format!("/api/v1/leases/{lease}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let outcome: StageOutcome = round_trip("the completion", &r.body);
    assert_eq!(outcome.status, StageStatus::Succeeded);

    let page: ChainPage = round_trip(
        "the chain list",
        &app.get("/api/v1/chains", ADMIN).await.body,
    );
    let id = &page.chains[0].id;
    let r = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await;
    let chain: ChainWithReport = round_trip("the chain with its report", &r.body);
    assert_eq!(chain.detail.chain.status, ChainStatus::Running);
    assert_eq!(chain.detail.stages[0].status, StageStatus::Succeeded);
    assert_eq!(chain.report.models[0].checkpoint, checkpoint);
    let r = app
        .get(&format!("/api/v1/stages/{}/metrics", grant.stage_id), ADMIN)
        .await;
    let metrics: MetricsReply = round_trip("the metrics", &r.body);
    assert_eq!(metrics.series["loss"].values, [2.5]);
    let r = app.get("/api/v1/workers", ADMIN).await;
    let workers: Vec<Worker> = round_trip("the worker list", &r.body);
    assert_eq!(workers[0].host.as_deref(), Some("lab-1"));
}
