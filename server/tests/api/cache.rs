//! The stage cache: two chains sharing the S1 config train S1 once (issue 5).

use reqwest::StatusCode;
use serde_json::{json, Value};

use crate::helpers::*;

fn ids(checkpoints: &Value) -> Vec<String> {
    checkpoints
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_str().unwrap().to_string())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_chains_sharing_s1_train_it_once_and_cache_false_trains_it_again() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;

    let a = app.submit(spec("a", &["L", "B"])).await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    assert_eq!(g["stage"], "s1:L");
    let a_s1 = g["stage_id"].as_str().unwrap().to_string();
    let l = g["lease_id"].as_str().unwrap().to_string();
    for kind in ["best", "last"] {
        let bytes = format!("L weights, {kind}").into_bytes();
        let r = app
            .put_checkpoint(&wt, &l, kind, "L", &sha256_hex(&bytes), bytes)
            .await;
        assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    }
    app.post_empty(&format!("/api/v1/leases/{l}/complete"), &wt)
        .await;
    let a_outputs = ids(&app
        .get(&format!("/api/v1/stages/{a_s1}/checkpoints"), ADMIN)
        .await
        .body);
    assert_eq!(a_outputs.len(), 2);

    // Same models, settings and dataset under another name: S1 succeeds at submission.
    let b = app.submit(spec("b", &["L", "B"])).await;
    let b_s1 = stage_named(&b, "s1:L");
    assert_eq!(b_s1["status"], "succeeded", "{b_s1}");
    assert_eq!(b_s1["attempt"], 0, "no lease");
    assert_eq!(b_s1["cached_from"], a_s1.as_str());
    assert_eq!(
        b_s1["cache_key"],
        stage_named(
            &app.get(
                &format!("/api/v1/chains/{}", a["id"].as_str().unwrap()),
                ADMIN
            )
            .await
            .body,
            "s1:L"
        )["cache_key"]
    );
    assert_eq!(b["status"], "running");
    let b_s1_id = b_s1["id"].as_str().unwrap();
    let b_outputs = ids(&app
        .get(&format!("/api/v1/stages/{b_s1_id}/checkpoints"), ADMIN)
        .await
        .body);
    assert_eq!(b_outputs, a_outputs, "the very same checkpoints");

    // Both S2s are ready with the same inputs: one trains, its twin waits for it.
    let g = app.lease(&wt, &w, 1).await.unwrap();
    assert_eq!(g["stage"], "s2:L>B");
    assert_eq!(g["chain_id"], a["id"]);
    let inputs = ids(&g["inputs"]);
    assert_eq!(inputs, [a_outputs[0].clone()], "best of L, from chain a");
    assert!(
        app.lease(&wt, &w, 0).await.is_none(),
        "b's S2 waits for its running twin"
    );
    let l2 = g["lease_id"].as_str().unwrap();
    app.post_empty(&format!("/api/v1/leases/{l2}/complete"), &wt)
        .await;
    let b = app
        .get(
            &format!("/api/v1/chains/{}", b["id"].as_str().unwrap()),
            ADMIN,
        )
        .await
        .body;
    let b_s2 = stage_named(&b, "s2:L>B");
    assert_eq!(b_s2["status"], "succeeded", "{b_s2}");
    assert_eq!(b_s2["cached_from"], g["stage_id"]);
    assert_eq!(stage_named(&b, "s3:L<>B")["status"], "queued");
    assert_eq!(
        app.counts().await["leases"],
        2,
        "S1 and S2 trained once each"
    );
    // Out of the way: their S3s would be granted first.
    for chain in [&a, &b] {
        let id = chain["id"].as_str().unwrap();
        app.post_empty(&format!("/api/v1/chains/{id}/cancel"), ADMIN)
            .await;
    }

    // A different S1 config is another stage.
    let mut other = spec("other", &["L"]);
    other["s1"]["iterations"] = json!(11);
    app.submit(other).await;
    let g = app.lease(&wt, &w, 1).await.expect("not cached");
    assert_eq!(g["stage"], "s1:L");
    app.post_empty(
        &format!(
            "/api/v1/leases/{}/complete",
            g["lease_id"].as_str().unwrap()
        ),
        &wt,
    )
    .await;

    // cache = false: the same S1 as chain a, trained again.
    let mut off = spec("no cache", &["L", "B"]);
    off["cache"] = json!(false);
    let c = app.submit(off).await;
    assert_eq!(stage_named(&c, "s1:L")["status"], "queued");
    let g = app.lease(&wt, &w, 1).await.expect("leased again");
    assert_eq!(g["chain_id"], c["id"]);
    assert_eq!(g["stage"], "s1:L");
    assert_eq!(g["attempt"], 1);
    assert_eq!(app.counts().await["leases"], 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_r2r_dataset_without_a_fingerprint_is_never_cached() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let r2r = |name: &str| {
        let mut s = spec(name, &["L"]);
        s["dataset"] = json!({"r2r": {"path": "data/r2r"}});
        s
    };
    for name in ["first", "second"] {
        app.submit(r2r(name)).await;
        let g = app.lease(&wt, &w, 1).await.expect("trained every time");
        assert!(g["config"]["dataset"]["r2r"].is_object());
        app.post_empty(
            &format!(
                "/api/v1/leases/{}/complete",
                g["lease_id"].as_str().unwrap()
            ),
            &wt,
        )
        .await;
    }
    assert_eq!(app.counts().await["leases"], 2);
}
