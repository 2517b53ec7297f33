//! Validation as its own jobs (issue 19): candidates of a training lease become evaluations
//! that other workers lease, score and report; the stage finishes, with the best candidate as
//! its best checkpoint, once the last of them is in.

use std::sync::Arc;
use std::time::Duration;

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use crate::helpers::*;

/// Uploads `bytes` as a candidate of `model` at `iteration`, to be scored on `splits`.
async fn put_candidate(
    app: &TestApp,
    worker_token: &str,
    key: &str,
    lease: &str,
    iteration: i64,
    splits: &str,
    bytes: Vec<u8>,
) -> Reply {
    let sha = sha256_hex(&bytes);
    let path = format!(
        "/api/v1/leases/{lease}/candidates?model=L&sha256={sha}&iteration={iteration}&splits={splits}"
    );
    let r = app
        .client
        .put(app.url(&path))
        .bearer_auth(worker_token)
        .header("Icod-Worker-Key", key)
        .body(bytes)
        .send()
        .await
        .expect("request sent");
    reply(r).await
}

/// Polls as a worker that evaluates: the evaluation granted, if the answer is one.
async fn poll_evaluation(app: &TestApp, wt: &str, worker: &str) -> Option<Value> {
    let r = app
        .send_as(
            Method::POST,
            &format!("/api/v1/workers/{worker}/lease?wait=0&evaluations=true"),
            Some(wt),
            Some(&app.worker_key(worker)),
            None,
        )
        .await;
    match r.status {
        StatusCode::OK => Some(r.body["evaluation"].clone()).filter(|e| !e.is_null()),
        StatusCode::NO_CONTENT => None,
        s => panic!("lease answered {s}: {:?}", r.body),
    }
}

fn scores(sr: f64, spl: f64) -> Value {
    json!({ "episodes": 4, "sr": sr, "spl": spl, "ne": 1.5, "osr": sr, "tl": 9.0,
            "ndtw": 0.5, "sdtw": 0.25 })
}

async fn report(app: &TestApp, wt: &str, worker: &str, id: &str, body: Value) -> Reply {
    app.send_as(
        Method::POST,
        &format!("/api/v1/evaluations/{id}/result"),
        Some(wt),
        Some(&app.worker_key(worker)),
        Some(body),
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stage_finishes_once_its_evaluations_are_in_with_the_best_candidate_as_its_best() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let reader = app.token("reader").await;
    let trainer = app.register(&wt, "trainer").await;
    let scorer = app.register(&wt, "scorer").await;
    let chain = app.submit(spec("ev", &["L"])).await;
    let chain_id = chain["id"].as_str().unwrap();
    let g = app.lease(&wt, &trainer, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap().to_string();
    let stage_id = g["stage_id"].as_str().unwrap().to_string();
    let key = app.worker_key(&trainer);

    let early: Vec<u8> = (0..5000u32).map(|i| (i % 251) as u8).collect();
    let late: Vec<u8> = (0..5000u32).map(|i| (i % 241) as u8).collect();
    let both = "val_seen,val_unseen";
    let r = put_candidate(&app, &wt, &key, &lease, 5, both, early.clone()).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    assert_eq!(r.body["evaluations"].as_array().unwrap().len(), 2);
    let again = put_candidate(&app, &wt, &key, &lease, 5, both, early.clone()).await;
    assert_eq!(again.status, StatusCode::CREATED);
    assert_eq!(
        again.body["evaluations"],
        json!([]),
        "a resent candidate queues nothing twice"
    );
    let r = put_candidate(&app, &wt, &key, &lease, 10, both, late.clone()).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);

    // Bad input is refused, naming the field; another worker may not upload to this lease.
    let bad = put_candidate(&app, &wt, &key, &lease, 15, "val_seen,test", late.clone()).await;
    assert_eq!(
        bad.status,
        StatusCode::UNPROCESSABLE_ENTITY,
        "{:?}",
        bad.body
    );
    assert_eq!(bad.body["error"]["field"], "splits");
    let other = app.worker_key(&scorer);
    let theirs = put_candidate(&app, &wt, &other, &lease, 15, both, late.clone()).await;
    assert_eq!(theirs.status, StatusCode::FORBIDDEN, "{:?}", theirs.body);

    // The trainer ends its training while evaluations are open: the stage keeps running.
    let done = app
        .post_empty(&format!("/api/v1/leases/{lease}/complete"), &wt)
        .await;
    assert_eq!(done.status, StatusCode::OK, "{:?}", done.body);
    assert_eq!(done.body["status"], "running");
    let detail = app
        .get(&format!("/api/v1/chains/{chain_id}"), &reader)
        .await
        .body;
    let stage = stage_named(&detail, "s1:L");
    assert_eq!(stage["status"], "running");
    assert_eq!(stage["evaluations"].as_array().unwrap().len(), 4);
    assert!(stage["evaluations"]
        .as_array()
        .unwrap()
        .iter()
        .all(|e| e["status"] == "queued"));

    // The scorer takes them oldest first and reports; iteration 5 scores higher on
    // val_unseen (0.5 + 0.375 against 0.25 + 0.25), though lower on val_seen.
    let want = [
        (5, "val_seen", 0.0, 0.0),
        (5, "val_unseen", 0.5, 0.375),
        (10, "val_seen", 1.0, 1.0),
        (10, "val_unseen", 0.25, 0.25),
    ];
    for (n, (iteration, split, sr, spl)) in want.into_iter().enumerate() {
        let e = poll_evaluation(&app, &wt, &scorer)
            .await
            .expect("an evaluation");
        assert_eq!(
            (e["iteration"].as_i64(), e["split"].as_str()),
            (Some(iteration), Some(split))
        );
        assert_eq!(e["model"], "L");
        assert_eq!(e["stage_id"], stage_id.as_str());
        let id = e["id"].as_str().unwrap().to_string();
        if n == 0 {
            // Its candidate's bytes, verified by hash.
            let blob = app
                .client
                .get(app.url(&format!("/api/v1/evaluations/{id}/checkpoint")))
                .bearer_auth(&wt)
                .header("Icod-Worker-Key", app.worker_key(&scorer))
                .send()
                .await
                .unwrap();
            assert_eq!(blob.status(), StatusCode::OK);
            assert_eq!(blob.bytes().await.unwrap().to_vec(), early);
            // Not the trainer's to report; no scores without episodes.
            let r = report(&app, &wt, &trainer, &id, scores(sr, spl)).await;
            assert_eq!(r.status, StatusCode::FORBIDDEN, "{:?}", r.body);
            let mut empty = scores(sr, spl);
            empty["episodes"] = json!(0);
            let r = report(&app, &wt, &scorer, &id, empty).await;
            assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY, "{:?}", r.body);
            assert_eq!(r.body["error"]["field"], "episodes");
            let beat = app
                .send_as(
                    Method::POST,
                    &format!("/api/v1/evaluations/{id}/heartbeat"),
                    Some(&wt),
                    Some(&app.worker_key(&scorer)),
                    None,
                )
                .await;
            assert_eq!(beat.status, StatusCode::OK, "{:?}", beat.body);
            assert_eq!(beat.body["cancel"], false);
        }
        let r = report(&app, &wt, &scorer, &id, scores(sr, spl)).await;
        assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
        assert_eq!(r.body["status"], "done");
        assert_eq!(r.body["sr"], sr);
        let twice = report(&app, &wt, &scorer, &id, scores(sr, spl)).await;
        assert_eq!(
            twice.status,
            StatusCode::OK,
            "reporting again answers the same"
        );
        let status = app
            .get(&format!("/api/v1/chains/{chain_id}"), &reader)
            .await
            .body;
        let want_status = if n == 3 { "succeeded" } else { "running" };
        assert_eq!(
            stage_named(&status, "s1:L")["status"],
            want_status,
            "after {n}"
        );
    }
    assert!(poll_evaluation(&app, &wt, &scorer).await.is_none());

    // The best checkpoint is the early candidate, at its iteration, on the completed lease.
    let listed = app
        .get(&format!("/api/v1/stages/{stage_id}/checkpoints"), &reader)
        .await
        .body;
    let best: Vec<&Value> = listed
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["kind"] == "best")
        .collect();
    assert_eq!(best.len(), 1, "{listed:?}");
    assert_eq!(best[0]["iteration"], 5);
    assert_eq!(best[0]["sha256"], sha256_hex(&early).as_str());
    assert_eq!(best[0]["lease_id"], lease.as_str());
    // The scores are the stage's validation points at the candidates' iterations.
    let metrics = app
        .get(
            &format!("/api/v1/stages/{stage_id}/metrics?keys=val_unseen/sr"),
            &reader,
        )
        .await;
    assert_eq!(metrics.status, StatusCode::OK, "{:?}", metrics.body);
    let text = metrics.body.to_string();
    assert!(text.contains("0.5") && text.contains("0.25"), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluation_that_keeps_failing_is_given_up_and_the_stage_finishes_without_it() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let reader = app.token("reader").await;
    let trainer = app.register(&wt, "trainer").await;
    let scorer = app.register(&wt, "scorer").await;
    let chain = app.submit(spec("ev-fail", &["L"])).await;
    let chain_id = chain["id"].as_str().unwrap();
    let g = app.lease(&wt, &trainer, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap().to_string();
    let key = app.worker_key(&trainer);
    let r = put_candidate(&app, &wt, &key, &lease, 3, "val_unseen", vec![7u8; 300]).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let done = app
        .post_empty(&format!("/api/v1/leases/{lease}/complete"), &wt)
        .await;
    assert_eq!(done.body["status"], "running");
    for attempt in 1..=3 {
        let e = poll_evaluation(&app, &wt, &scorer)
            .await
            .expect("queued again");
        let id = e["id"].as_str().unwrap();
        let r = app
            .send_as(
                Method::POST,
                &format!("/api/v1/evaluations/{id}/fail"),
                Some(&wt),
                Some(&app.worker_key(&scorer)),
                Some(json!({ "message": "out of memory" })),
            )
            .await;
        assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
        let want = if attempt < 3 { "queued" } else { "failed" };
        assert_eq!(r.body["status"], want, "after failure {attempt}");
        // A failure reported again is stale: the evaluation is no longer held.
        let again = app
            .send_as(
                Method::POST,
                &format!("/api/v1/evaluations/{id}/fail"),
                Some(&wt),
                Some(&app.worker_key(&scorer)),
                Some(json!({ "message": "again" })),
            )
            .await;
        assert_eq!(again.status, StatusCode::CONFLICT, "{:?}", again.body);
    }
    let detail = app
        .get(&format!("/api/v1/chains/{chain_id}"), &reader)
        .await
        .body;
    let stage = stage_named(&detail, "s1:L");
    assert_eq!(stage["status"], "succeeded");
    assert!(
        stage["last_error"]
            .as_str()
            .unwrap()
            .contains("out of memory"),
        "{stage:?}"
    );
    assert_eq!(detail["status"], "succeeded");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluation_whose_worker_stops_heartbeating_is_queued_again_for_another() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.lease_duration = Duration::from_secs(1)).await;
    let wt = app.token("worker").await;
    let trainer = app.register(&wt, "trainer").await;
    let lost = app.register(&wt, "lost").await;
    let other = app.register(&wt, "other").await;
    app.submit(spec("ev-expire", &["L"])).await;
    let g = app.lease(&wt, &trainer, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap().to_string();
    let key = app.worker_key(&trainer);
    let r = put_candidate(&app, &wt, &key, &lease, 2, "val_seen", vec![1u8; 100]).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let e = poll_evaluation(&app, &wt, &lost).await.expect("granted");
    let id = e["id"].as_str().unwrap().to_string();
    assert!(
        poll_evaluation(&app, &wt, &other).await.is_none(),
        "held by `lost`"
    );
    // Training heartbeats on; the evaluation's worker does not.
    let mut regranted = None;
    for _ in 0..40 {
        tokio::time::sleep(Duration::from_millis(200)).await;
        let beat = app
            .post_empty(&format!("/api/v1/leases/{lease}/heartbeat"), &wt)
            .await;
        assert_eq!(beat.status, StatusCode::OK);
        if let Some(e) = poll_evaluation(&app, &wt, &other).await {
            regranted = Some(e);
            break;
        }
    }
    let e = regranted.expect("the expired evaluation is granted to another worker");
    assert_eq!(e["id"], id.as_str());
    let late = report(&app, &wt, &lost, &id, scores(0.5, 0.5)).await;
    assert_eq!(late.status, StatusCode::FORBIDDEN, "{:?}", late.body);
    let r = report(&app, &wt, &other, &id, scores(0.5, 0.5)).await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["worker"], "other");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_attempt_discards_the_evaluations_of_the_work_it_redoes() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.lease_duration = Duration::from_secs(1)).await;
    let wt = app.token("worker").await;
    let reader = app.token("reader").await;
    let first = app.register(&wt, "first").await;
    let second = app.register(&wt, "second").await;
    let chain = app.submit(spec("ev-redo", &["L"])).await;
    let chain_id = chain["id"].as_str().unwrap();
    let g = app.lease(&wt, &first, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap().to_string();
    let key = app.worker_key(&first);
    let r = put_candidate(&app, &wt, &key, &lease, 4, "val_seen", vec![4u8; 100]).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    // The first worker dies with no resume checkpoint: attempt 2 starts afresh.
    let mut g2 = None;
    for _ in 0..40 {
        if let Some(g) = app.lease(&wt, &second, 1).await {
            g2 = Some(g);
            break;
        }
    }
    let g2 = g2.expect("the stage is leased again once the first lease expires");
    assert_eq!(g2["attempt"], 2);
    let detail = app
        .get(&format!("/api/v1/chains/{chain_id}"), &reader)
        .await
        .body;
    let evaluations = stage_named(&detail, "s1:L")["evaluations"].clone();
    assert_eq!(evaluations[0]["status"], "discarded", "{evaluations:?}");
    assert!(poll_evaluation(&app, &wt, &second).await.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluation_goes_only_where_its_stage_could_run_and_waits_for_nobody_else() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let mut placed = spec("placed", &["L"]);
    placed["placement"] = json!({ "models": { "L": { "label": "big" } } });
    let placed = app.submit(placed).await;
    // N.B. not cached: placement is not in the cache key, and a twin of the placed stage
    // would wait for it instead of training.
    let mut free = spec("free", &["L"]);
    free["cache"] = json!(false);
    let free = app.submit(free).await;
    let mut ids = Vec::new();
    for (name, labels) in [
        ("big-trainer", json!({ "big": "" })),
        ("trainer", json!({})),
        ("small-scorer", json!({})),
        ("big-scorer", json!({ "big": "" })),
    ] {
        let r = app
            .register_as(&wt, json!({ "name": name, "labels": labels }))
            .await;
        assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
        ids.push(r.body["id"].as_str().unwrap().to_string());
    }
    let [big_trainer, trainer, small, big] = [&ids[0], &ids[1], &ids[2], &ids[3]];
    let g = app.lease(&wt, big_trainer, 1).await.expect("a grant");
    assert_eq!(g["chain_id"], placed["id"]);
    let placed_lease = g["lease_id"].as_str().unwrap().to_string();
    let g = app.lease(&wt, trainer, 1).await.expect("a grant");
    assert_eq!(g["chain_id"], free["id"]);
    let free_lease = g["lease_id"].as_str().unwrap().to_string();

    // The placed stage's candidate is queued first, the free one's second.
    let bytes: Vec<u8> = (0..3000u32).map(|i| (i % 239) as u8).collect();
    for (who, lease) in [(big_trainer, &placed_lease), (trainer, &free_lease)] {
        let key = app.worker_key(who);
        let r = put_candidate(&app, &wt, &key, lease, 5, "val_seen", bytes.clone()).await;
        assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    }

    // A worker without the label skips the older, placed one and takes the free one.
    let e = poll_evaluation(&app, &wt, small)
        .await
        .expect("the free stage's evaluation");
    assert_eq!(e["chain_id"], free["id"]);
    assert!(
        poll_evaluation(&app, &wt, small).await.is_none(),
        "the placed one is not for a worker without the label"
    );
    let e = poll_evaluation(&app, &wt, big)
        .await
        .expect("the placed stage's evaluation");
    assert_eq!(e["chain_id"], placed["id"]);
    assert_eq!(e["stage"], "s1:L");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_blob_already_scored_on_a_split_takes_those_scores_instead_of_a_worker() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let reader = app.token("reader").await;
    let trainer = app.register(&wt, "trainer").await;
    let scorer = app.register(&wt, "scorer").await;
    let chain = app.submit(spec("reuse", &["L"])).await;
    let chain_id = chain["id"].as_str().unwrap().to_string();
    let g = app.lease(&wt, &trainer, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap().to_string();
    let stage_id = g["stage_id"].as_str().unwrap().to_string();
    let key = app.worker_key(&trainer);
    let bytes: Vec<u8> = (0..5000u32).map(|i| (i % 239) as u8).collect();

    // Scored once, on val_seen.
    let r = put_candidate(&app, &wt, &key, &lease, 5, "val_seen", bytes.clone()).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let e = poll_evaluation(&app, &wt, &scorer)
        .await
        .expect("an evaluation");
    let first = e["id"].as_str().unwrap().to_string();
    let r = report(&app, &wt, &scorer, &first, scores(0.75, 0.5)).await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);

    // The same bytes again at iteration 10, on both splits: val_seen takes the scores at
    // once, val_unseen (never scored) is queued for a worker.
    let r = put_candidate(
        &app,
        &wt,
        &key,
        &lease,
        10,
        "val_seen,val_unseen",
        bytes.clone(),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    assert_eq!(r.body["evaluations"].as_array().unwrap().len(), 2);
    let detail = app
        .get(&format!("/api/v1/chains/{chain_id}"), &reader)
        .await
        .body;
    let evaluations = stage_named(&detail, "s1:L")["evaluations"].clone();
    let at = |split: &str| -> Value {
        evaluations
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["iteration"] == 10 && e["split"] == split)
            .cloned()
            .unwrap_or_else(|| panic!("no evaluation on {split}: {evaluations:?}"))
    };
    let seen = at("val_seen");
    assert_eq!(seen["status"], "done", "{seen:?}");
    assert_eq!(seen["reused_from"], first.as_str());
    assert_eq!(
        (seen["sr"].as_f64(), seen["spl"].as_f64()),
        (Some(0.75), Some(0.5))
    );
    assert!(seen["worker_id"].is_null(), "no worker ran it: {seen:?}");
    let unseen = at("val_unseen");
    assert_eq!(unseen["status"], "queued", "{unseen:?}");
    assert!(unseen["reused_from"].is_null());
    // The reused scores are the stage's validation point at iteration 10, as if scored there.
    let m = app
        .get(
            &format!("/api/v1/stages/{stage_id}/metrics?keys=val_seen/sr"),
            &reader,
        )
        .await;
    assert_eq!(m.status, StatusCode::OK, "{:?}", m.body);
    assert_eq!(
        m.body["series"]["val_seen/sr"]["iterations"],
        json!([5, 10])
    );
    assert_eq!(
        m.body["series"]["val_seen/sr"]["values"],
        json!([0.75, 0.75])
    );
    // A worker is given only what was not scored before.
    let e = poll_evaluation(&app, &wt, &scorer)
        .await
        .expect("val_unseen's evaluation");
    assert_eq!(
        (e["iteration"].as_i64(), e["split"].as_str()),
        (Some(10), Some("val_unseen"))
    );
    assert!(poll_evaluation(&app, &wt, &scorer).await.is_none());

    // Other evaluation settings make other scores: the same bytes are scored again.
    let mut other = spec("reuse-other-settings", &["L"]);
    other["s1"]["eval_episodes"] = json!(3);
    let other_chain = app.submit(other).await;
    let trainer2 = app.register(&wt, "trainer-2").await;
    let g2 = app.lease(&wt, &trainer2, 1).await.unwrap();
    assert_eq!(g2["chain_id"], other_chain["id"]);
    let lease2 = g2["lease_id"].as_str().unwrap().to_string();
    let key2 = app.worker_key(&trainer2);
    let r = put_candidate(&app, &wt, &key2, &lease2, 5, "val_seen", bytes).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let detail = app
        .get(
            &format!("/api/v1/chains/{}", other_chain["id"].as_str().unwrap()),
            &reader,
        )
        .await
        .body;
    let e = &stage_named(&detail, "s1:L")["evaluations"][0];
    assert_eq!(e["status"], "queued", "{e:?}");
    assert!(e["reused_from"].is_null());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_placed_stage_s_evaluations_say_they_wait_while_every_able_worker_is_busy() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let mut s = spec("placed evaluations", &["L"]);
    s["placement"] = json!({ "models": { "L": { "label": "big" } } });
    let chain = app.submit(s).await;
    let id = chain["id"].as_str().unwrap();
    let small = app
        .register_as(&wt, json!({ "name": "small", "labels": {} }))
        .await
        .body["id"]
        .as_str()
        .unwrap()
        .to_string();
    let big = app
        .register_as(&wt, json!({ "name": "big-1", "labels": { "big": "" } }))
        .await
        .body["id"]
        .as_str()
        .unwrap()
        .to_string();
    let g = app.lease(&wt, &big, 1).await.expect("big-1 trains s1:L");
    let lease = g["lease_id"].as_str().unwrap().to_string();
    let r = put_candidate(
        &app,
        &wt,
        &app.worker_key(&big),
        &lease,
        5,
        "val_unseen",
        b"L at 5".to_vec(),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);

    // small may not take it, and big-1 trains: the evaluation says so.
    assert!(poll_evaluation(&app, &wt, &small).await.is_none());
    let evaluation = |detail: &Value| stage_named(detail, "s1:L")["evaluations"][0].clone();
    let detail = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    assert_eq!(evaluation(&detail)["status"], "queued");
    let why = "waiting for an idle worker with label big: big-1 is running s1:L";
    assert_eq!(evaluation(&detail)["waiting"], why);
    let (_, page) = html(&app, &format!("/chains/{id}"), Some(ADMIN)).await;
    assert!(page.contains(&format!("1 queued, {why}")), "{page}");

    // Another worker with the label is idle: nothing to explain, and it takes the job.
    let spare = app
        .register_as(&wt, json!({ "name": "big-2", "labels": { "big": "" } }))
        .await
        .body["id"]
        .as_str()
        .unwrap()
        .to_string();
    let detail = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    assert!(evaluation(&detail).get("waiting").is_none(), "{detail}");
    assert!(poll_evaluation(&app, &wt, &spare).await.is_some());
}
