//! The dashboard's server side (issue 7): the report tables in `GET /api/v1/chains/{id}` by
//! hand-computed rules, the pages' numbers, and who may read and act.

use reqwest::StatusCode;
use serde_json::{json, Value};

use crate::helpers::*;

/// All seven metrics of one validation, `sr` and `spl` as given.
fn validation(prefix: &str, split: &str, it: i64, sr: f64, spl: f64) -> Vec<Value> {
    [
        ("sr", sr),
        ("spl", spl),
        ("ne", 5.0 + it as f64),
        ("osr", 0.5),
        ("tl", 9.0),
        ("ndtw", 0.4),
        ("sdtw", 0.2),
    ]
    .into_iter()
    .map(|(m, v)| json!({"iteration": it, "key": format!("{prefix}{split}/{m}"), "value": v}))
    .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_report_scores_the_best_checkpoint_at_its_iteration_and_shows_the_workers_costs() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let chain = app.submit(spec("report", &["L", "B"])).await;
    let id = chain["id"].as_str().unwrap();
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap();
    // SR + SPL on val_unseen: 0.30 at 10, 0.55 at 20, 0.55 at 30 (SR 0.35): the runner's
    // rule keeps the first best, 20, though 30 has the highest SR, and uploads its best
    // checkpoint at 20. The report scores the checkpoint at that iteration, as recorded.
    let mut points = Vec::new();
    for (it, sr, spl) in [(10, 0.2, 0.1), (20, 0.3, 0.25), (30, 0.35, 0.2)] {
        points.extend(validation("", "val_unseen", it, sr, spl));
        points.extend(validation("", "val_seen", it, sr + 0.1, spl + 0.1));
    }
    for (m, v) in [("fps", 123.5), ("params_m", 1.25), ("gflops", 0.75)] {
        points.push(json!({"iteration": 30, "key": format!("L/{m}"), "value": v}));
    }
    let r = app
        .post(
            &format!("/api/v1/leases/{lease}/metrics"),
            &wt,
            json!({ "points": points }),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let weights = b"best weights".to_vec();
    let key = app.key_for(&format!("/api/v1/leases/{lease}"));
    let at = Upload {
        key: key.as_deref(),
        iteration: 20,
        sha256: None,
    };
    let r = app
        .put_checkpoint_as(&wt, at, lease, "best", "L", weights)
        .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let r = app
        .post_empty(&format!("/api/v1/leases/{lease}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);

    let r = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await;
    assert_eq!(r.status, StatusCode::OK);
    let models = r.body["report"]["models"].as_array().unwrap();
    assert_eq!(models.len(), 1, "only L has an output yet: {}", r.body);
    let l = &models[0];
    assert_eq!(l["model"], "L");
    assert_eq!(l["stage"], "s1:L");
    assert_eq!(l["checkpoint"]["kind"], "best");
    assert_eq!(l["hidden"], 64, "tiny-l");
    assert_eq!(l["fps"], 123.5);
    assert_eq!(l["params_m"], 1.25);
    assert_eq!(l["gflops"], 0.75);
    assert_eq!(l["val_unseen"]["sr"], 0.3);
    assert_eq!(l["val_unseen"]["spl"], 0.25);
    assert_eq!(l["val_unseen"]["ne"], 25.0, "NE of iteration 20");
    assert_eq!(l["val_seen"]["sr"], 0.4);
    assert_eq!(r.body["report"]["s3"], json!([]));

    // The chains page: 1 of 7 stages done, the highest val_unseen SR L reported, none for B.
    let (status, page) = html(&app, "/", Some(ADMIN)).await;
    assert_eq!(status, StatusCode::OK);
    assert!(page.contains("1/3"), "{page}");
    assert!(page.contains(r#"data-model="L">L 35.0<"#), "{page}");
    assert!(page.contains(r#"data-model="B">B –<"#), "{page}");
    // The chain page's models table: the same numbers as the API.
    let (status, page) = html(&app, &format!("/chains/{id}"), Some(ADMIN)).await;
    assert_eq!(status, StatusCode::OK);
    for cell in [
        r#"<td data-field="sr">30.0</td>"#,
        r#"<td data-field="spl">25.0</td>"#,
        r#"<td data-field="ne">25.00</td>"#,
        r#"<td data-field="fps">123.5</td>"#,
    ] {
        assert!(page.contains(cell), "{cell} missing:\n{page}");
    }
    // A fragment is one block of the page; an unknown one is refused.
    let (status, boxes) = html(&app, &format!("/chains/{id}?fragment=boxes"), Some(ADMIN)).await;
    assert_eq!(status, StatusCode::OK);
    assert!(
        boxes.contains(r#"data-stage="s1:L" data-status="succeeded""#),
        "{boxes}"
    );
    assert!(!boxes.contains("<html"), "{boxes}");
    let (status, _) = html(&app, &format!("/chains/{id}?fragment=nope"), Some(ADMIN)).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reading_needs_a_token_and_acting_needs_an_admin() {
    let app = spawn_app().await;
    let reader = app.token("reader").await;
    let chain = app.submit(spec("auth", &["L", "B"])).await;
    let id = chain["id"].as_str().unwrap();

    for path in ["/", &format!("/chains/{id}"), "/workers"] {
        let (status, page) = html(&app, path, None).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED, "{path}");
        assert!(page.contains(r#"id="login""#), "{path}: {page}");
        let (status, _) = html(&app, path, Some("revoked-or-made-up")).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED, "{path}");
        let (status, _) = html(&app, path, Some(&reader)).await;
        assert_eq!(status, StatusCode::OK, "{path}");
    }
    // The cookie reads the API too (the pages' scripts use it).
    let (status, _) = html(&app, &format!("/api/v1/chains/{id}"), Some(&reader)).await;
    assert_eq!(status, StatusCode::OK);

    let no_redirect = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let login = |token: &str| {
        no_redirect
            .post(app.url("/login"))
            .form(&[("token", token), ("next", "//evil.example/")])
            .send()
    };
    let r = login("made-up").await.unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    assert!(r.text().await.unwrap().contains("not a valid token"));
    let r = login(&reader).await.unwrap();
    assert_eq!(r.status(), StatusCode::SEE_OTHER);
    assert_eq!(r.headers()["location"], "/", "never off-site");
    let cookie = r.headers()["set-cookie"].to_str().unwrap();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );

    // A reader cannot act; nothing changes.
    let act = |token: &str, verb: &str| {
        no_redirect
            .post(app.url(&format!("/chains/{id}/{verb}")))
            .header("cookie", format!("icod_token={token}"))
            .send()
    };
    let r = act(&reader, "cancel").await.unwrap();
    assert_eq!(r.status(), StatusCode::FORBIDDEN);
    assert!(r.text().await.unwrap().contains("admin token"));
    let r = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await;
    assert_eq!(r.body["status"], "queued");
    for (verb, status) in [("pause", "paused"), ("resume", "queued")] {
        let r = act(ADMIN, verb).await.unwrap();
        assert_eq!(r.status(), StatusCode::SEE_OTHER, "{verb}");
        let r = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await;
        assert_eq!(r.body["status"], status, "after {verb}");
    }
    let r = act(ADMIN, "cancel").await.unwrap();
    assert_eq!(r.status(), StatusCode::SEE_OTHER);
    let r = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await;
    assert_eq!(r.body["status"], "canceled");

    // Bad input: named, 4xx, an HTML page.
    let (status, page) = html(&app, "/?status=bogus", Some(ADMIN)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(page.contains("status:"), "{page}");
    let (status, page) = html(&app, "/chains/not-a-uuid", Some(ADMIN)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(page.contains("id:"), "{page}");
    let (status, page) = html(
        &app,
        "/chains/00000000-0000-7000-8000-000000000000",
        Some(ADMIN),
    )
    .await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert!(page.contains("no chain with id"), "{page}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_open_dashboard_reads_without_a_token_but_does_not_act() {
    let app = spawn_app_with(std::sync::Arc::new(tempfile::tempdir().unwrap()), |c| {
        c.open_dashboard = true
    })
    .await;
    let chain = app.submit(spec("open", &["L"])).await;
    let id = chain["id"].as_str().unwrap();
    let (status, page) = html(&app, &format!("/chains/{id}"), None).await;
    assert_eq!(status, StatusCode::OK);
    assert!(page.contains("reading without a token"), "{page}");
    assert!(!page.contains(r#"id="cancel""#), "{page}");
    let r = app
        .client
        .post(app.url(&format!("/chains/{id}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::FORBIDDEN);
    // Reading the API needs no token either; writing still does.
    let r = app
        .send(
            reqwest::Method::GET,
            &format!("/api/v1/chains/{id}"),
            None,
            None,
        )
        .await;
    assert_eq!(r.status, StatusCode::OK);
    let r = app
        .send(
            reqwest::Method::POST,
            &format!("/api/v1/chains/{id}/cancel"),
            None,
            None,
        )
        .await;
    assert_eq!(r.status, StatusCode::FORBIDDEN, "{:?}", r.body);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn iterations_per_second_and_eta_come_from_when_points_arrived() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w-rate").await;
    let mut s = spec("rate", &["L"]);
    s["s1"]["iterations"] = json!(100);
    let chain = app.submit(s).await;
    let id = chain["id"].as_str().unwrap();
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let lease = g["lease_id"].as_str().unwrap();
    for it in 1..=21 {
        let point = json!({"iteration": it, "key": "loss", "value": 1.0});
        let r = app
            .post(
                &format!("/api/v1/leases/{lease}/metrics"),
                &wt,
                json!({ "points": [point] }),
            )
            .await;
        assert_eq!(r.status, StatusCode::OK);
    }
    // As if the batch of iteration i had arrived (21 − i) × 2 s before the last: 20 iterations
    // in 40 s, 0.5 it/s, and 79 iterations left: 158 s. From the last one's time, not each
    // batch's own, so the time the 21 requests took does not count (on a loaded machine it
    // made 0.49 it/s).
    let pool = app.database().await;
    sqlx::query(
        "UPDATE metric_batches SET received_at =
             (SELECT MAX(received_at) FROM metric_batches) - (21 - max_iteration) * 2000",
    )
    .execute(&pool)
    .await
    .unwrap();
    pool.close().await;
    let (_, boxes) = html(&app, &format!("/chains/{id}?fragment=boxes"), Some(ADMIN)).await;
    assert!(boxes.contains(r#"data-iteration="21">21 / 100"#), "{boxes}");
    assert!(boxes.contains("0.50 it/s"), "{boxes}");
    assert!(boxes.contains("ETA 2 min 38 s"), "{boxes}");
    assert!(boxes.contains("on w-rate"), "{boxes}");
    let (_, workers) = html(&app, "/workers", Some(ADMIN)).await;
    assert!(
        workers.contains(r#"data-worker="w-rate" data-status="busy""#),
        "{workers}"
    );
    assert!(workers.contains("<td>0.50</td>"), "{workers}");
}

/// Finishes the one stage (S1) of the newest chain: validation at iteration 20 with this
/// val_unseen SR and SPL (val_seen 0.1 higher), and its best checkpoint there.
async fn finish_s1(app: &TestApp, wt: &str, w: &str, sr: f64, spl: f64) {
    let g = app.lease(wt, w, 1).await.expect("the chain's S1 is ready");
    let lease = g["lease_id"].as_str().unwrap();
    let mut points = validation("", "val_unseen", 20, sr, spl);
    points.extend(validation("", "val_seen", 20, sr + 0.1, spl + 0.1));
    let r = app
        .post(
            &format!("/api/v1/leases/{lease}/metrics"),
            wt,
            json!({ "points": points }),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let key = app.key_for(&format!("/api/v1/leases/{lease}"));
    let at = Upload {
        key: key.as_deref(),
        iteration: 20,
        sha256: None,
    };
    let weights = format!("weights {sr}").into_bytes();
    let r = app
        .put_checkpoint_as(wt, at, lease, "best", "L", weights)
        .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    let r = app
        .post_empty(&format!("/api/v1/leases/{lease}/complete"), wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);
}

/// The compare page: a tag's finished chains as the paper's tables, two seeds of one
/// configuration averaged (mean ± sample sd), an unfinished or untagged chain left out, the β
/// table drawn; a bad id is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_compare_page_averages_a_tags_seeds_into_the_papers_tables() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let tagged = |name: &str, seed: u64, kd: Value| {
        let mut s = spec(name, &["L"]);
        s["tags"] = json!(["sweep"]);
        s["s1"]["seed"] = json!(seed);
        s["kd"] = kd;
        s
    };
    app.submit(tagged("mkrw", 1, json!({}))).await;
    finish_s1(&app, &wt, &w, 0.5, 0.25).await;
    app.submit(tagged("equal-a", 2, json!({"weighting": "equal"})))
        .await;
    finish_s1(&app, &wt, &w, 0.25, 0.125).await;
    app.submit(tagged("equal-b", 3, json!({"weighting": "equal"})))
        .await;
    finish_s1(&app, &wt, &w, 0.75, 0.375).await;
    let mut untagged = spec("untagged", &["L"]);
    untagged["s1"]["seed"] = json!(4);
    untagged["kd"] = json!({"weighting": "equal"});
    app.submit(untagged).await;
    finish_s1(&app, &wt, &w, 0.0, 0.0).await;
    let running = app.submit(tagged("running", 5, json!({"beta": 0.3}))).await;

    let (status, page) = html(&app, "/compare?tag=sweep", Some(ADMIN)).await;
    assert_eq!(status, StatusCode::OK, "{page}");
    let row = |table: &str, label: &str| -> String {
        let at = page
            .find(&format!(r#"data-table="{table}""#))
            .unwrap_or_else(|| panic!("no {table} table:\n{page}"));
        let rest = &page[at..];
        let start = rest
            .find(&format!(r#"data-row="{label}""#))
            .unwrap_or_else(|| panic!("no row {label} in {table}"));
        rest[start..rest[start..].find("</tr>").unwrap() + start].to_string()
    };
    // equal: SR 25 and 75 → 50 ± 35.4 (√((25² + 25²)/1)); SPL 12.5 and 37.5 → 25.0 ± 17.7.
    let equal = row("weighting", "equal");
    assert!(equal.contains(r#"<td data-field="runs">2</td>"#), "{equal}");
    assert!(
        equal.contains(r#"<td data-field="val_unseen/sr">50.0 ± 35.4</td>"#),
        "{equal}"
    );
    assert!(
        equal.contains(r#"<td data-field="val_unseen/spl">25.0 ± 17.7</td>"#),
        "{equal}"
    );
    assert!(
        equal.contains(r#"<td data-field="val_seen/sr">60.0 ± 35.4</td>"#),
        "{equal}"
    );
    let mkrw = row("weighting", "mkrw");
    assert!(
        mkrw.contains(r#"<td data-field="val_unseen/sr">50.0</td>"#),
        "{mkrw}"
    );
    assert!(row("table4", "#1 T V L G B").contains(r#"<td data-field="runs">1</td>"#));
    assert!(
        page.contains(r#"data-chart="beta""#),
        "the β table is drawn: {page}"
    );
    assert!(
        page.contains(&format!("/chains/{}", running["id"].as_str().unwrap())),
        "left out, with a link"
    );
    assert!(!page.contains("untagged"), "{page}");
    let (status, _) = html(&app, "/compare?ids=nope", Some(ADMIN)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    let (status, empty) = html(&app, "/compare", Some(ADMIN)).await;
    assert_eq!(status, StatusCode::OK);
    assert!(!empty.contains("data-table="), "{empty}");
}
