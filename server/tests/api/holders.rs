//! Issue 13: a lease answers only to the worker it was granted to; an attempt that continues
//! from iteration r takes the points past r out of the stage's series; a two-model stage
//! continues from the newest iteration both models reached, and lineage says exactly that.

use std::sync::Arc;
use std::time::Duration;

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use crate::helpers::*;

fn lease_id(grant: &Value) -> String {
    grant["lease_id"].as_str().unwrap().to_string()
}

fn loss_points(from: i64, to: i64) -> Value {
    let points: Vec<Value> = (from..=to)
        .map(|i| json!({"iteration": i, "key": "loss", "value": 1.0 / i as f64}))
        .collect();
    json!({ "points": points })
}

async fn series(app: &TestApp, stage: &str, query: &str) -> (Vec<i64>, i64) {
    let r = app
        .get(
            &format!("/api/v1/stages/{stage}/metrics?keys=loss&max_points=100000{query}"),
            ADMIN,
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let s = &r.body["series"]["loss"];
    let iterations = s["iterations"]
        .as_array()
        .map(|a| a.iter().map(|v| v.as_i64().unwrap()).collect())
        .unwrap_or_default();
    (iterations, s["total"].as_i64().unwrap_or(0))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lease_answers_only_to_the_worker_it_was_granted_to() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let other_token = app.token("worker").await;
    app.submit(spec("holders", &["L"])).await;
    // a and b share a token, as the workers of one lab do; c has a token of its own.
    let a = app.register(&wt, "a").await;
    let b = app.register(&wt, "b").await;
    let c = app.register(&other_token, "c").await;
    let (key_a, key_b, key_c) = (app.worker_key(&a), app.worker_key(&b), app.worker_key(&c));
    let grant = app.lease(&wt, &a, 1).await.expect("s1 granted to a");
    let lease = lease_id(&grant);
    let before = app.counts().await;

    let verbs: [(&str, Option<Value>); 4] = [
        ("heartbeat", None),
        ("metrics", Some(loss_points(1, 3))),
        ("complete", None),
        (
            "fail",
            Some(json!({"retryable": false, "message": "hijacked"})),
        ),
    ];
    for key in [&key_b, &key_c] {
        let token = if key == &key_b { &wt } else { &other_token };
        for (verb, body) in &verbs {
            let r = app
                .send_as(
                    Method::POST,
                    &format!("/api/v1/leases/{lease}/{verb}"),
                    Some(token),
                    Some(key),
                    body.clone(),
                )
                .await;
            assert_eq!(r.status, StatusCode::FORBIDDEN, "{verb}: {:?}", r.body);
            assert!(
                r.body["error"]["message"]
                    .as_str()
                    .unwrap()
                    .contains("another worker"),
                "{verb}: {:?}",
                r.body
            );
        }
        let upload = Upload {
            key: Some(key),
            iteration: 1,
            sha256: None,
        };
        let r = app
            .put_checkpoint_as(token, upload, &lease, "best", "L", b"forged".to_vec())
            .await;
        assert_eq!(r.status, StatusCode::FORBIDDEN, "{:?}", r.body);
    }
    // A worker token leases only as a worker registered with it, and only as itself.
    for (token, key, who) in [
        (&other_token, &key_a, &a),
        (&wt, &key_b, &a),
        (&other_token, &key_c, &a),
    ] {
        let r = app
            .send_as(
                Method::POST,
                &format!("/api/v1/workers/{who}/lease?wait=0"),
                Some(token),
                Some(key),
                None,
            )
            .await;
        assert_eq!(r.status, StatusCode::FORBIDDEN, "{:?}", r.body);
    }
    // Without the key the protocol refuses, naming the header.
    let r = app
        .send_as(
            Method::POST,
            &format!("/api/v1/leases/{lease}/heartbeat"),
            Some(&wt),
            None,
            None,
        )
        .await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST, "{:?}", r.body);
    assert_eq!(r.body["error"]["field"], "Icod-Worker-Key");
    assert_eq!(app.counts().await, before, "nothing was stored");

    // The holder is unaffected.
    let r = app
        .post_empty(&format!("/api/v1/leases/{lease}/heartbeat"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let r = app
        .post(
            &format!("/api/v1/leases/{lease}/metrics"),
            &wt,
            loss_points(1, 3),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let r = app
        .post_empty(&format!("/api/v1/leases/{lease}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["status"], "succeeded");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_attempt_that_continues_from_r_takes_the_points_past_r_out_of_the_series() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.lease_duration = Duration::from_secs(1)).await;
    let wt = app.token("worker").await;
    let chain = app.submit(spec("one series", &["L"])).await;
    let stage = stage_named(&chain, "s1:L")["id"]
        .as_str()
        .unwrap()
        .to_string();
    let (a, b) = (app.register(&wt, "a").await, app.register(&wt, "b").await);

    let first = app.lease(&wt, &a, 1).await.expect("granted");
    assert!(first["resume"].as_array().unwrap().is_empty());
    assert_eq!(first["resume_iteration"], Value::Null);
    let l1 = lease_id(&first);
    let r = app
        .post(
            &format!("/api/v1/leases/{l1}/metrics"),
            &wt,
            loss_points(1, 12),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let key_a = app.worker_key(&a);
    for (kind, iteration, bytes) in [
        ("best", 5, &b"best of 5"[..]),
        ("resume", 10, b"state of 10"),
        ("best", 12, b"best of 12, past the resume point"),
    ] {
        let at = Upload {
            key: Some(&key_a),
            iteration,
            sha256: None,
        };
        let r = app
            .put_checkpoint_as(&wt, at, &l1, kind, "L", bytes.to_vec())
            .await;
        assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    }

    // a goes silent; b continues from iteration 10 with the best as of then.
    let second = app.lease(&wt, &b, 5).await.expect("requeued and granted");
    assert_eq!(second["attempt"], 2);
    assert_eq!(second["resume_iteration"], 10);
    let resume = second["resume"].as_array().unwrap();
    let mut got: Vec<(String, i64)> = resume
        .iter()
        .map(|c| {
            (
                c["kind"].as_str().unwrap().to_string(),
                c["iteration"].as_i64().unwrap(),
            )
        })
        .collect();
    got.sort();
    assert_eq!(got, [("best".to_string(), 5), ("resume".to_string(), 10)]);

    // The series holds the surviving history once: 1..=10 of attempt 1.
    assert_eq!(series(&app, &stage, "").await, ((1..=10).collect(), 10));
    let l2 = lease_id(&second);
    let r = app
        .post(
            &format!("/api/v1/leases/{l2}/metrics"),
            &wt,
            loss_points(11, 15),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(series(&app, &stage, "").await, ((1..=15).collect(), 15));
    // Attempt 1's own points are still there, the discarded ones included.
    assert_eq!(
        series(&app, &stage, &format!("&lease={l1}")).await,
        ((1..=12).collect(), 12)
    );
    assert_eq!(
        series(&app, &stage, &format!("&lease={l2}")).await,
        ((11..=15).collect(), 5)
    );

    let r = app
        .get(&format!("/api/v1/stages/{stage}/leases"), ADMIN)
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let leases = r.body.as_array().unwrap();
    let summary: Vec<(i64, &str, Value)> = leases
        .iter()
        .map(|l| {
            (
                l["attempt"].as_i64().unwrap(),
                l["status"].as_str().unwrap(),
                l["resumed_from"].clone(),
            )
        })
        .collect();
    assert_eq!(
        summary,
        [(1, "expired", Value::Null), (2, "active", json!(10))]
    );
    assert_eq!(leases[0]["worker_id"], a.as_str());
    assert_eq!(leases[1]["worker_id"], b.as_str());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_two_model_stage_continues_from_the_newest_iteration_both_reached() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.lease_duration = Duration::from_secs(1)).await;
    let wt = app.token("worker").await;
    app.submit(spec("pairs", &["L", "S"])).await;
    let (a, b) = (app.register(&wt, "a").await, app.register(&wt, "b").await);
    let key_a = app.worker_key(&a);
    let upload = |lease: String, kind: &'static str, model: &'static str, iteration: i64| {
        let (app, wt, key) = (&app, &wt, &key_a);
        async move {
            let bytes = format!("{kind} {model} {iteration} {lease}").into_bytes();
            let at = Upload {
                key: Some(key),
                iteration,
                sha256: None,
            };
            let r = app
                .put_checkpoint_as(wt, at, &lease, kind, model, bytes)
                .await;
            assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
            r.body["id"].as_str().unwrap().to_string()
        }
    };
    // S1 and S2 succeed; S3 (both models learn) is the stage under test.
    for (stage, models) in [("s1:L", &["L"][..]), ("s2:L>S", &["L", "S"])] {
        let g = app.lease(&wt, &a, 1).await.expect("granted");
        assert_eq!(g["stage"], stage);
        for m in models {
            upload(lease_id(&g), "best", m, 0).await;
        }
        let r = app
            .post_empty(&format!("/api/v1/leases/{}/complete", lease_id(&g)), &wt)
            .await;
        assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    }
    let g = app.lease(&wt, &a, 1).await.expect("s3 granted");
    assert_eq!(g["stage"], "s3:L<>S");
    let l1 = lease_id(&g);
    let l10 = upload(l1.clone(), "resume", "L", 10).await;
    let s10 = upload(l1.clone(), "resume", "S", 10).await;
    let best_s = upload(l1.clone(), "best", "S", 10).await;
    // Killed between the two uploads of iteration 20.
    let l20 = upload(l1.clone(), "resume", "L", 20).await;

    let g2 = app.lease(&wt, &b, 5).await.expect("requeued");
    assert_eq!(g2["attempt"], 2);
    assert_eq!(g2["resume_iteration"], 10);
    let mut ids: Vec<&str> = g2["resume"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_str().unwrap())
        .collect();
    ids.sort();
    let mut want = vec![l10.as_str(), s10.as_str(), best_s.as_str()];
    want.sort();
    assert_eq!(ids, want);

    // Lineage names what attempt 2 was told to use, and nothing else.
    let l2 = lease_id(&g2);
    for (id, consumed) in [(&l10, true), (&s10, true), (&best_s, true), (&l20, false)] {
        let r = app.get(&format!("/api/v1/checkpoints/{id}"), ADMIN).await;
        assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
        let consumers: Vec<&str> = r.body["consumers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["lease_id"].as_str().unwrap())
            .collect();
        assert_eq!(
            consumers.contains(&l2.as_str()),
            consumed,
            "{id}: {consumers:?}"
        );
    }
}
