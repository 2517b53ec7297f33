//! Chains: expansion into stages, dependencies, listing, and the operator's verbs.

use std::collections::HashSet;
use std::time::Duration;

use reqwest::StatusCode;
use serde_json::json;

use crate::helpers::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_four_model_chain_expands_to_design_mds_seven_stages_with_resolved_settings() {
    let app = spawn_app().await;
    let mut s = spec("paper", &["L", "B", "M", "S"]);
    s["s2"] = json!({"iterations": 7});
    s["s3"] = json!({"lr": 5e-6});
    let chain = app.submit(s).await;
    assert_eq!(chain["status"], "queued");
    let stages = chain["stages"].as_array().unwrap();
    let names: Vec<&str> = stages.iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        ["s1:L", "s2:L>B", "s3:L<>B", "s4:B>M", "s3:B<>M", "s4:M>S", "s3:M<>S"]
    );
    for (i, s) in stages.iter().enumerate() {
        let deps: Vec<&str> = s["depends_on"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_str().unwrap())
            .collect();
        if i == 0 {
            assert!(deps.is_empty());
        } else {
            assert_eq!(deps, [names[i - 1]], "{}", names[i]);
        }
        assert_eq!(s["status"], "queued");
        assert_eq!(s["attempt"], 0);
        assert_eq!(s["max_attempts"], 3);
    }
    let s1 = stage_named(&chain, "s1:L");
    assert_eq!(s1["config"]["settings"]["iterations"], 10);
    assert!(s1["config"].get("kd").is_none(), "S1 distils nothing");
    assert_eq!(s1["config"]["teacher"]["preset"], "tiny-l");
    let s4 = stage_named(&chain, "s4:B>M");
    assert_eq!(
        s4["config"]["settings"]["iterations"], 7,
        "S4 takes the [s2] settings"
    );
    assert_eq!(s4["config"]["kd"]["beta"], 0.7);
    assert_eq!(s4["config"]["student"]["preset"], "tiny-m");
    assert_eq!(
        stage_named(&chain, "s3:M<>S")["config"]["settings"]["lr"],
        5e-6
    );
    assert_eq!(chain["spec"]["name"], "paper");
    let counts = app.counts().await;
    assert_eq!(
        (counts["chains"], counts["stages"], counts["stage_deps"]),
        (1, 7, 6)
    );

    // Only S1 is ready; S2 becomes ready when it succeeds.
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    assert_eq!(g["stage"], "s1:L");
    assert_eq!(g["kind"], "s1");
    assert!(app.lease(&wt, &w, 0).await.is_none(), "s2 waits for s1");
    let l = g["lease_id"].as_str().unwrap();
    assert_eq!(
        app.post_empty(&format!("/api/v1/leases/{l}/complete"), &wt)
            .await
            .status,
        StatusCode::OK
    );
    let g = app.lease(&wt, &w, 1).await.unwrap();
    assert_eq!(g["stage"], "s2:L>B");
    assert_eq!(
        (g["teacher"].as_str(), g["student"].as_str()),
        (Some("L"), Some("B"))
    );
    let id = chain["id"].as_str().unwrap();
    assert_eq!(
        app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body["status"],
        "running"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn listing_pages_with_a_cursor_and_filters_by_status() {
    let app = spawn_app().await;
    let mut ids = vec![];
    for i in 0..5 {
        ids.push(
            app.submit(spec(&format!("c{i}"), &["L"])).await["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    let last = ids.last().unwrap().clone();
    app.post_empty(&format!("/api/v1/chains/{last}/pause"), ADMIN)
        .await;
    let mut seen = vec![];
    let mut cursor: Option<String> = None;
    let mut pages = 0;
    loop {
        let q = match &cursor {
            Some(c) => format!("/api/v1/chains?limit=2&cursor={c}"),
            None => "/api/v1/chains?limit=2".to_string(),
        };
        let page = app.get(&q, ADMIN).await.body;
        pages += 1;
        for c in page["chains"].as_array().unwrap() {
            seen.push(c["id"].as_str().unwrap().to_string());
        }
        match page["next_cursor"].as_str() {
            Some(c) => cursor = Some(c.to_string()),
            None => break,
        }
    }
    assert_eq!(pages, 3);
    let mut newest_first = ids.clone();
    newest_first.reverse();
    assert_eq!(seen, newest_first);
    assert_eq!(seen.iter().collect::<HashSet<_>>().len(), 5);
    let paused = app.get("/api/v1/chains?status=paused", ADMIN).await.body;
    let paused: Vec<&str> = paused["chains"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_str().unwrap())
        .collect();
    assert_eq!(paused, [last.as_str()]);
    let queued = app.get("/api/v1/chains?status=queued", ADMIN).await.body;
    assert_eq!(queued["chains"].as_array().unwrap().len(), 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn listing_filters_by_tag() {
    let app = spawn_app().await;
    let mut tagged = vec![];
    for (i, tags) in [&["sweep"][..], &[], &["sweep", "beta"], &["sweeps"]]
        .into_iter()
        .enumerate()
    {
        let mut s = spec(&format!("t{i}"), &["L"]);
        s["tags"] = serde_json::json!(tags);
        let id = app.submit(s).await["id"].as_str().unwrap().to_string();
        if tags.contains(&"sweep") {
            tagged.push(id);
        }
    }
    let ids = |body: &serde_json::Value| -> Vec<String> {
        body["chains"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["id"].as_str().unwrap().to_string())
            .collect()
    };
    tagged.reverse();
    let page = app.get("/api/v1/chains?tag=sweep", ADMIN).await.body;
    assert_eq!(ids(&page), tagged, "exactly the chains carrying the tag");
    let page = app
        .get("/api/v1/chains?tag=sweep&limit=1", ADMIN)
        .await
        .body;
    assert_eq!(ids(&page), tagged[..1]);
    let next = page["next_cursor"].as_str().unwrap();
    let rest = app
        .get(&format!("/api/v1/chains?tag=sweep&cursor={next}"), ADMIN)
        .await
        .body;
    assert_eq!(ids(&rest), tagged[1..]);
    let none = app.get("/api/v1/chains?tag=nothing", ADMIN).await.body;
    assert!(ids(&none).is_empty());
    let r = app.get("/api/v1/chains?tag=", ADMIN).await;
    assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY, "{}", r.body);
    assert_eq!(r.body["error"]["field"], "tag");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pause_holds_back_new_grants_and_resume_releases_them() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let id = app.submit(spec("p", &["L"])).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let r = app
        .post_empty(&format!("/api/v1/chains/{id}/pause"), ADMIN)
        .await;
    assert_eq!(r.body["status"], "paused");
    assert!(
        app.lease(&wt, &w, 1).await.is_none(),
        "paused: nothing granted"
    );
    let (app, wt, w) = (std::sync::Arc::new(app), wt.clone(), w.clone());
    let poll = {
        let (app, wt, w) = (app.clone(), wt.clone(), w.clone());
        tokio::spawn(async move { app.lease(&wt, &w, 5).await })
    };
    tokio::time::sleep(Duration::from_millis(200)).await;
    let r = app
        .post_empty(&format!("/api/v1/chains/{id}/resume"), ADMIN)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    let g = poll
        .await
        .unwrap()
        .expect("resume wakes the waiting worker");
    assert_eq!(g["chain_id"], id.as_str());
    let c = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    assert_eq!(c["status"], "running");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_tells_the_running_worker_to_stop_and_ends_every_stage() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let id = app.submit(spec("c", &["L", "B"])).await["id"]
        .as_str()
        .unwrap()
        .to_string();
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let l = g["lease_id"].as_str().unwrap();
    let r = app
        .post_empty(&format!("/api/v1/chains/{id}/cancel"), ADMIN)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.body["status"], "canceled");
    assert!(r.body["stages"]
        .as_array()
        .unwrap()
        .iter()
        .all(|s| s["status"] == "canceled"));
    let hb = app
        .post_empty(&format!("/api/v1/leases/{l}/heartbeat"), &wt)
        .await;
    assert_eq!(hb.status, StatusCode::OK);
    assert_eq!(hb.body["cancel"], true);
    let hb = app
        .post_empty(&format!("/api/v1/leases/{l}/heartbeat"), &wt)
        .await;
    assert_eq!(
        hb.status,
        StatusCode::CONFLICT,
        "the lease ended with the cancel"
    );
    let r = app
        .post_empty(&format!("/api/v1/chains/{id}/cancel"), ADMIN)
        .await;
    assert_eq!(r.status, StatusCode::OK, "cancel is idempotent");
    let r = app
        .post_empty(&format!("/api/v1/chains/{id}/resume"), ADMIN)
        .await;
    assert_eq!(r.status, StatusCode::CONFLICT);
    assert!(app.lease(&wt, &w, 0).await.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failures_use_up_attempts_with_backoff_and_retry_requeues_failed_stages() {
    let dir = std::sync::Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.max_attempts = 2).await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let id = app.submit(spec("f", &["L"])).await["id"]
        .as_str()
        .unwrap()
        .to_string();

    let g = app.lease(&wt, &w, 1).await.unwrap();
    let l = g["lease_id"].as_str().unwrap();
    let r = app
        .post(
            &format!("/api/v1/leases/{l}/fail"),
            &wt,
            json!({"retryable": true, "message": "out of memory"}),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["status"], "queued");
    let not_before = r.body["not_before"].as_i64().unwrap();
    assert!(app.lease(&wt, &w, 0).await.is_none(), "backing off");
    let g = app
        .lease(&wt, &w, 3)
        .await
        .expect("granted after the backoff");
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64;
    assert!(now >= not_before);
    assert_eq!(g["attempt"], 2);
    let l = g["lease_id"].as_str().unwrap();
    let r = app
        .post(
            &format!("/api/v1/leases/{l}/fail"),
            &wt,
            json!({"retryable": true, "message": "again"}),
        )
        .await;
    assert_eq!(r.body["status"], "failed", "two failures of two allowed");
    let c = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    assert_eq!(c["status"], "failed");
    assert_eq!(c["stages"][0]["failures"], 2);
    assert!(c["stages"][0]["last_error"]
        .as_str()
        .unwrap()
        .contains("again"));

    let r = app
        .post_empty(&format!("/api/v1/chains/{id}/retry"), ADMIN)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.body["status"], "queued");
    assert_eq!(r.body["stages"][0]["failures"], 0);
    let g = app.lease(&wt, &w, 1).await.expect("retried");
    assert_eq!(g["attempt"], 3);
    let l = g["lease_id"].as_str().unwrap();
    let r = app
        .post(
            &format!("/api/v1/leases/{l}/fail"),
            &wt,
            json!({"retryable": false, "message": "bad spec"}),
        )
        .await;
    assert_eq!(
        r.body["status"], "failed",
        "a non-retryable failure is final at once"
    );
}

/// `[retry]` in the spec overrides the server's attempts and backoff for that chain only.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_specs_retry_settings_override_the_servers() {
    let dir = std::sync::Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.max_attempts = 5).await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let mut one = spec("once", &["L"]);
    one["retry"] = json!({"max_attempts": 1});
    let id = app.submit(one).await["id"].as_str().unwrap().to_string();
    let c = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    assert_eq!(c["stages"][0]["max_attempts"], 1);
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let l = g["lease_id"].as_str().unwrap();
    let r = app
        .post(
            &format!("/api/v1/leases/{l}/fail"),
            &wt,
            json!({"retryable": true, "message": "oom"}),
        )
        .await;
    assert_eq!(
        r.body["status"], "failed",
        "one attempt allowed: {:?}",
        r.body
    );

    let mut slow = spec("slow", &["L"]);
    slow["dataset"]["synthetic"]["seed"] = json!(2);
    slow["retry"] = json!({"backoff_seconds": 30.0});
    app.submit(slow).await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let l = g["lease_id"].as_str().unwrap();
    let before = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64;
    let r = app
        .post(
            &format!("/api/v1/leases/{l}/fail"),
            &wt,
            json!({"retryable": true, "message": "oom"}),
        )
        .await;
    assert_eq!(r.body["status"], "queued");
    let wait = r.body["not_before"].as_i64().unwrap() - before;
    assert!(
        (29_000..=31_000).contains(&wait),
        "the spec's 30 s backoff, not the server's 0.2 s: {wait} ms"
    );

    for (retry, field) in [
        (json!({"max_attempts": 0}), "retry.max_attempts"),
        (json!({"backoff_seconds": -1.0}), "retry.backoff_seconds"),
        (json!({"attempts": 2}), ""),
    ] {
        let mut bad = spec("bad", &["L"]);
        bad["retry"] = retry.clone();
        let r = app.post("/api/v1/chains", ADMIN, bad).await;
        assert_eq!(
            r.status,
            StatusCode::UNPROCESSABLE_ENTITY,
            "{retry}: {:?}",
            r.body
        );
        if !field.is_empty() {
            assert_eq!(r.body["error"]["field"], field, "{retry}");
        }
    }
}
