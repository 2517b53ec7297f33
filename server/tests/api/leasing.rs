//! The lease protocol: exclusive grants under concurrency, expiry, fencing, idempotent
//! completion.

use std::collections::HashSet;
use std::sync::Arc;
use std::time::Duration;

use reqwest::StatusCode;
use serde_json::json;

use crate::helpers::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifty_long_polling_workers_over_ten_stages_lease_each_exactly_once() {
    let app = Arc::new(spawn_app().await);
    let wt = app.token("worker").await;
    // Half the stages are ready before the workers ask, half arrive while they wait. Each on
    // its own dataset seed: identical stages would be merged by the stage cache.
    let distinct = |name: String, seed: u64| {
        let mut s = spec(&name, &["L"]);
        s["dataset"]["synthetic"]["seed"] = json!(seed);
        s
    };
    for i in 0..5 {
        app.submit(distinct(format!("early {i}"), i)).await;
    }
    let mut workers = vec![];
    for i in 0..50 {
        workers.push(app.register(&wt, &format!("w{i}")).await);
    }
    let mut polls = vec![];
    for w in workers {
        let (app, wt) = (app.clone(), wt.clone());
        polls.push(tokio::spawn(async move { app.lease(&wt, &w, 4).await }));
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    for i in 0..5 {
        app.submit(distinct(format!("late {i}"), 100 + i)).await;
    }
    let mut granted = vec![];
    let mut empty = 0;
    for p in polls {
        match p.await.unwrap() {
            Some(g) => granted.push(g),
            None => empty += 1,
        }
    }
    let stages: HashSet<String> = granted
        .iter()
        .map(|g| g["stage_id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(granted.len(), 10, "ten grants");
    assert_eq!(stages.len(), 10, "ten distinct stages: none leased twice");
    assert_eq!(empty, 40);
    assert!(granted.iter().all(|g| g["attempt"] == 1));
    let counts = app.counts().await;
    assert_eq!(counts["leases"], 10);
    assert_eq!(
        app.scalar("SELECT CAST(COUNT(*) AS TEXT) FROM stages WHERE status = 'running'")
            .await,
        "10"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_expired_lease_is_fenced_out_and_the_stage_runs_again_as_attempt_2() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.lease_duration = Duration::from_secs(1)).await;
    let wt = app.token("worker").await;
    let chain = app.submit(spec("expiry", &["L", "B"])).await;
    let (a, b) = (app.register(&wt, "a").await, app.register(&wt, "b").await);
    let first = app.lease(&wt, &a, 1).await.expect("s1 granted");
    assert_eq!(first["stage"], "s1:L");
    assert_eq!(first["attempt"], 1);
    let old = first["lease_id"].as_str().unwrap().to_string();
    let r = app
        .post(
            &format!("/api/v1/leases/{old}/metrics"),
            &wt,
            json!({"points": [{"iteration": 0, "key": "loss", "value": 1.5}]}),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);

    // Worker a goes silent; b long-polls and gets the stage once the sweeper requeues it.
    let second = app.lease(&wt, &b, 5).await.expect("requeued and granted");
    assert_eq!(second["stage_id"], first["stage_id"]);
    assert_eq!(second["attempt"], 2);
    let new = second["lease_id"].as_str().unwrap().to_string();
    assert_ne!(new, old);

    let before = app.counts().await;
    let r = app
        .post_empty(&format!("/api/v1/leases/{old}/heartbeat"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::CONFLICT, "{:?}", r.body);
    assert_eq!(r.body["error"]["code"], "stale_lease");
    let r = app
        .post(
            &format!("/api/v1/leases/{old}/metrics"),
            &wt,
            json!({"points": [{"iteration": 1, "key": "loss", "value": 1.0}]}),
        )
        .await;
    assert_eq!(r.status, StatusCode::CONFLICT);
    let bytes = b"weights of a zombie".to_vec();
    let r = app
        .put_checkpoint(&wt, &old, "best", "L", &sha256_hex(&bytes), bytes)
        .await;
    assert_eq!(r.status, StatusCode::CONFLICT, "{:?}", r.body);
    let r = app
        .post_empty(&format!("/api/v1/leases/{old}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::CONFLICT);
    let r = app
        .post(
            &format!("/api/v1/leases/{old}/fail"),
            &wt,
            json!({"retryable": true, "message": "late"}),
        )
        .await;
    assert_eq!(r.status, StatusCode::CONFLICT);
    assert_eq!(
        app.counts().await,
        before,
        "no row of the stale lease stored"
    );
    assert!(app.files_under("blobs").is_empty(), "no blob stored");
    assert!(app.files_under("tmp").is_empty(), "no temp file left");
    let stored = app
        .scalar("SELECT CAST(COUNT(*) AS TEXT) FROM metric_packs WHERE last_iteration >= 1")
        .await;
    assert_eq!(stored, "0");

    // The lost worker did not use up an attempt.
    let id = chain["id"].as_str().unwrap();
    let detail = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    let s1 = stage_named(&detail, "s1:L");
    assert_eq!(s1["attempt"], 2);
    assert_eq!(s1["failures"], 0);
    assert_eq!(s1["current_lease"], new.as_str());
    assert_eq!(
        app.scalar(&format!("SELECT status FROM leases WHERE id = '{old}'"))
            .await,
        "expired"
    );

    // The current lease works, and completing twice is idempotent.
    let r = app
        .post_empty(&format!("/api/v1/leases/{new}/heartbeat"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.body["cancel"], false);
    let r = app
        .post_empty(&format!("/api/v1/leases/{new}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["status"], "succeeded");
    let after_first = app.counts().await;
    let r = app
        .post_empty(&format!("/api/v1/leases/{new}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.body["status"], "succeeded");
    assert_eq!(app.counts().await, after_first);
    let r = app
        .post_empty(&format!("/api/v1/leases/{old}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::CONFLICT, "the old lease stays fenced");
    // After a heartbeat-less lease period, the completed stage is not requeued.
    tokio::time::sleep(Duration::from_millis(1300)).await;
    let detail = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    assert_eq!(stage_named(&detail, "s1:L")["status"], "succeeded");
    assert_eq!(stage_named(&detail, "s2:L>B")["status"], "queued");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn heartbeats_keep_a_lease_alive_past_its_first_expiry() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.lease_duration = Duration::from_secs(1)).await;
    let wt = app.token("worker").await;
    app.submit(spec("alive", &["L"])).await;
    let w = app.register(&wt, "w").await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap();
    for _ in 0..6 {
        tokio::time::sleep(Duration::from_millis(400)).await;
        let r = app
            .post_empty(&format!("/api/v1/leases/{lease}/heartbeat"), &wt)
            .await;
        assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    }
    let r = app
        .post_empty(&format!("/api/v1/leases/{lease}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(app.counts().await["leases"], 1);
}

/// A worker's description of its machine is stored and listed; bad values are refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn registration_records_the_machine_and_workers_are_listed() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let r = app
        .register_as(
            &wt,
            json!({"name": "w1", "host": "lab-3", "cores": 2, "memory_mib": 24576, "version": "0.1.0"}),
        )
        .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let old = app.register(&wt, "w0").await;
    let reader = app.token("reader").await;
    let list = app.get("/api/v1/workers", &reader).await;
    assert_eq!(list.status, StatusCode::OK);
    let rows = list.body.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    let w1 = rows.iter().find(|w| w["name"] == "w1").unwrap();
    assert_eq!(
        (&w1["host"], &w1["cores"], &w1["memory_mib"], &w1["version"]),
        (&json!("lab-3"), &json!(2), &json!(24576), &json!("0.1.0"))
    );
    let w0 = rows.iter().find(|w| w["id"] == old.as_str()).unwrap();
    assert!(
        w0["host"].is_null() && w0["cores"].is_null(),
        "name-only registration"
    );
    for (body, field) in [
        (json!({"name": "w", "cores": 0}), "cores"),
        (json!({"name": "w", "host": ""}), "host"),
        (json!({"name": "w", "memory_mib": 0}), "memory_mib"),
    ] {
        let r = app
            .post("/api/v1/workers/register", &wt, body.clone())
            .await;
        assert_eq!(
            r.status,
            StatusCode::UNPROCESSABLE_ENTITY,
            "{body}: {:?}",
            r.body
        );
        assert_eq!(r.body["error"]["field"], field, "{body}");
    }
    assert_eq!(
        app.get("/api/v1/workers", &reader)
            .await
            .body
            .as_array()
            .unwrap()
            .len(),
        2
    );
}

/// `registered_at` and `last_seen_at` of worker `id`, as `GET /api/v1/workers` gives them.
async fn seen_times(app: &TestApp, id: &str) -> (i64, i64) {
    let workers = app.get("/api/v1/workers", ADMIN).await.body;
    let w = workers
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["id"] == id)
        .unwrap_or_else(|| panic!("no worker {id} in {workers}"));
    (
        w["registered_at"].as_i64().unwrap(),
        w["last_seen_at"].as_i64().unwrap(),
    )
}

/// A worker whose polls find nothing is still heard from: its `last_seen_at` moves at every
/// empty poll, so the dashboard shows it idle, not offline (only grants used to record it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_empty_poll_records_that_the_worker_was_seen() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "waiting").await;
    let (registered, before) = seen_times(&app, &w).await;
    assert_eq!(before, registered);
    assert!(app.lease(&wt, &w, 1).await.is_none());
    let (_, after) = seen_times(&app, &w).await;
    assert!(after >= registered + 1000, "{registered} → {after}");
}

/// A grant records that its worker was seen, for a stage with placement requirements (whose
/// grant reads the worker's facts) and for one without.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grant_records_that_the_worker_was_seen() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app
        .register_as(&wt, json!({ "name": "granted", "cores": 2 }))
        .await;
    assert_eq!(w.status, StatusCode::CREATED, "{:?}", w.body);
    let w = w.body["id"].as_str().unwrap().to_string();
    let (_, mut before) = seen_times(&app, &w).await;
    for placed in [false, true] {
        let mut chain = spec(&format!("placed {placed}"), &["L"]);
        if placed {
            chain["placement"] = json!({ "s1": { "cores": ">=1" } });
            // Not the first chain's twin, which would wait for the first one's stage to end.
            chain["s1"]["iterations"] = json!(11);
        }
        let chain = app.submit(chain).await;
        tokio::time::sleep(Duration::from_millis(20)).await;
        let grant = app.lease(&wt, &w, 0).await.expect("the stage");
        assert_eq!(grant["chain_id"], chain["id"], "placed {placed}");
        let (_, after) = seen_times(&app, &w).await;
        assert!(after >= before + 20, "placed {placed}: {before} → {after}");
        before = after;
    }
}

/// A poll may skip its own look for a ready stage when another look that began after it
/// arrived found none (`Store::grant`); a poll that arrives after that look, as here, must
/// look again and see what was submitted since. `wait=0`: one look, no periodic second one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_poll_after_an_empty_look_sees_the_stage_submitted_since() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let (a, b) = (app.register(&wt, "a").await, app.register(&wt, "b").await);
    assert!(
        app.lease(&wt, &a, 0).await.is_none(),
        "nothing is queued yet"
    );
    let chain = app.submit(spec("after the look", &["L"])).await;
    let grant = app.lease(&wt, &b, 0).await.expect("the new stage");
    assert_eq!(grant["chain_id"], chain["id"]);
    assert!(app.lease(&wt, &a, 0).await.is_none(), "granted once");
}

/// Whether `notified` fires within `within`.
async fn woken(
    notified: std::pin::Pin<&mut tokio::sync::futures::Notified<'_>>,
    within: Duration,
) -> bool {
    tokio::time::timeout(within, notified).await.is_ok()
}

/// A store on a new test database with one registered worker, and on PostgreSQL its relay
/// running (until the token is canceled), as a server's would: for the tests of who is woken.
async fn store_with_a_worker(
    dir: &std::path::Path,
) -> (
    icod_server::store::Store,
    String,
    tokio_util::sync::CancellationToken,
) {
    use icod_server::store::tokens::Role;
    use icod_server::store::Store;
    let url = test_database_url(dir);
    create_test_database(&url).await;
    let store = Store::open(&url).await.unwrap();
    let stop = tokio_util::sync::CancellationToken::new();
    if url.starts_with("postgres") {
        let relay = icod_server::relay::Relay::connect(&url).await.unwrap();
        tokio::spawn(relay.run(store.clone(), stop.clone()));
    }
    let token = store.create_token("w", Role::Worker).await.unwrap();
    let worker = store
        .register_worker(
            &icod_server::store::workers::WorkerInfo {
                name: "w".into(),
                ..Default::default()
            },
            &token.info.id,
        )
        .await
        .unwrap()
        .worker;
    (store, worker.id, stop)
}

/// A grant readies no stage, so it wakes no long poll (`Store::grant` commits without
/// waking), nor does its notification coming back through this server's own relay on
/// PostgreSQL (`icod_server::relay`); a submission wakes them, once. Each wake-up sets every waiting
/// poll looking again, which on two cores delayed the next grant (issue 19).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grant_wakes_no_waiter_and_a_submission_wakes_them_once() {
    let dir = tempfile::tempdir().unwrap();
    let (store, worker, stop) = store_with_a_worker(dir.path()).await;
    let mut heard = store.events.subscribe();
    let spec: icod_api::spec::ChainSpec = serde_json::from_value(spec("wakes", &["L"])).unwrap();

    let submitted = store.ready.notified();
    tokio::pin!(submitted);
    submitted.as_mut().enable();
    store.create_chain(&spec, 3).await.unwrap();
    // N.B. at once: on PostgreSQL the relay hears the commit a moment later.
    let echoed = store.ready.notified();
    tokio::pin!(echoed);
    echoed.as_mut().enable();
    assert!(
        woken(submitted, Duration::from_secs(5)).await,
        "a submission wakes the waiters"
    );
    // Its events are out (on PostgreSQL: back through the relay) before the next look.
    let first = tokio::time::timeout(Duration::from_secs(10), heard.recv()).await;
    assert!(matches!(first, Ok(Ok(_))), "the submission's event");
    assert!(
        !woken(echoed, Duration::from_millis(300)).await,
        "the relay woke this server's waiters for its own commit a second time"
    );

    let granting = store.ready.notified();
    tokio::pin!(granting);
    granting.as_mut().enable();
    store
        .grant(&worker, Duration::from_secs(60))
        .await
        .unwrap()
        .expect("the stage");
    for _ in 0..2 {
        let event = tokio::time::timeout(Duration::from_secs(10), heard.recv()).await;
        assert!(
            matches!(event, Ok(Ok(_))),
            "the grant's events: stage and chain running"
        );
    }
    assert!(
        !woken(granting, Duration::from_millis(300)).await,
        "a grant woke the waiters"
    );
    stop.cancel();
}

/// A stage's success wakes the long polls only when some stage is ready after it (here its
/// dependent); the last stage of a chain readies none, and its wake-up set every poll looking
/// while the next submission was being granted (issue 19).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_completion_wakes_the_waiters_only_when_a_stage_is_ready_after_it() {
    let dir = tempfile::tempdir().unwrap();
    let (store, worker, stop) = store_with_a_worker(dir.path()).await;
    let spec: icod_api::spec::ChainSpec =
        serde_json::from_value(spec("wakes", &["L", "B"])).unwrap();
    store.create_chain(&spec, 3).await.unwrap();
    let mut woke = Vec::new();
    while let Some(grant) = store.grant(&worker, Duration::from_secs(60)).await.unwrap() {
        let completing = store.ready.notified();
        tokio::pin!(completing);
        completing.as_mut().enable();
        let outcome = store.complete(&grant.lease_id, &worker).await.unwrap();
        assert_eq!(outcome.status, icod_api::status::StageStatus::Succeeded);
        woke.push((
            grant.stage,
            woken(completing, Duration::from_millis(300)).await,
        ));
    }
    assert!(
        woke.len() >= 2,
        "a chain of L and B has several stages: {woke:?}"
    );
    let (last, readying) = woke.split_last().unwrap();
    assert!(
        readying.iter().all(|(_, woke)| *woke),
        "a completion that readied the next stage woke no waiter: {woke:?}"
    );
    assert!(
        !last.1,
        "the chain's last completion woke the waiters: {woke:?}"
    );
    stop.cancel();
}
