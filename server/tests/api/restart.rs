//! A killed server restarted on the same database loses nothing, and a worker holding a lease
//! can go on reporting within the grace period.

use std::sync::Arc;
use std::time::Duration;

use reqwest::StatusCode;
use serde_json::json;

use crate::helpers::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_restarts_with_every_row_and_live_leases_get_a_grace_period() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let short = |c: &mut icod_server::Config| c.lease_duration = Duration::from_secs(2);
    let app = spawn_app_with(dir.clone(), short).await;
    let wt = app.token("worker").await;
    let chain = app.submit(spec("restart", &["L", "B"])).await;
    let chain_id = chain["id"].as_str().unwrap().to_string();
    let w = app.register(&wt, "w").await;
    let g1 = app.lease(&wt, &w, 1).await.unwrap();
    let l1 = g1["lease_id"].as_str().unwrap().to_string();
    let weights = vec![7u8; 4096];
    let r = app
        .put_checkpoint(
            &wt,
            &l1,
            "best",
            "L",
            &sha256_hex(&weights),
            weights.clone(),
        )
        .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let checkpoint = r.body["id"].as_str().unwrap().to_string();
    let r = app
        .post_empty(&format!("/api/v1/leases/{l1}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    let g2 = app.lease(&wt, &w, 1).await.unwrap();
    assert_eq!(g2["stage"], "s2:L>B");
    assert_eq!(
        g2["inputs"][0]["id"],
        checkpoint.as_str(),
        "s2 consumes s1's best"
    );
    let l2 = g2["lease_id"].as_str().unwrap().to_string();
    let points: Vec<_> = (0..20)
        .map(|i| json!({"iteration": i, "key": "loss", "value": 1.0 / (1.0 + i as f64)}))
        .collect();
    let r = app
        .post(
            &format!("/api/v1/leases/{l2}/metrics"),
            &wt,
            json!({ "points": points }),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK);
    let before = app.counts().await;
    let detail_before = app
        .get(&format!("/api/v1/chains/{chain_id}"), ADMIN)
        .await
        .body;

    let keys = app.kill();
    // Longer than the lease: without the grace period, l2 would be expired at once.
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let app = spawn_app_with(dir, short).await;
    app.adopt_keys(keys);
    assert_eq!(app.counts().await, before, "every row survived");
    let detail = app
        .get(&format!("/api/v1/chains/{chain_id}"), ADMIN)
        .await
        .body;
    assert_eq!(detail["stages"], detail_before["stages"]);
    assert_eq!(stage_named(&detail, "s2:L>B")["status"], "running");

    let r = app
        .post_empty(&format!("/api/v1/leases/{l2}/heartbeat"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK, "grace period: {:?}", r.body);
    let r = app
        .post(
            &format!("/api/v1/leases/{l2}/metrics"),
            &wt,
            json!({"points": [{"iteration": 20, "key": "loss", "value": 0.01}]}),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK);
    let r = app
        .client
        .get(app.url(&format!("/api/v1/checkpoints/{checkpoint}/blob")))
        .bearer_auth(ADMIN)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.bytes().await.unwrap().to_vec(), weights);
    let r = app
        .post_empty(&format!("/api/v1/leases/{l2}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    let c = app
        .get(&format!("/api/v1/chains/{chain_id}"), ADMIN)
        .await
        .body;
    assert_eq!(c["status"], "running", "s3 is still to run");
    app.stop().await.expect("graceful shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lease_whose_worker_never_returns_expires_after_the_grace_period() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let short = |c: &mut icod_server::Config| c.lease_duration = Duration::from_secs(1);
    let app = spawn_app_with(dir.clone(), short).await;
    let wt = app.token("worker").await;
    app.submit(spec("orphan", &["L"])).await;
    let w = app.register(&wt, "w").await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let keys = app.kill();
    let app = spawn_app_with(dir, short).await;
    app.adopt_keys(keys);
    let w2 = app.register(&wt, "w2").await;
    let again = app
        .lease(&wt, &w2, 4)
        .await
        .expect("requeued after the grace period");
    assert_eq!(again["stage_id"], g["stage_id"]);
    assert_eq!(again["attempt"], 2);
}
