//! `GET /api/v1/events` (SSE) and `GET /metrics` (Prometheus).

use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{json, Value};

use crate::helpers::*;

/// Reads SSE frames from `r` until `n` events arrived (comments and keep-alives skipped):
/// `(id, event, data)` each.
async fn read_events(r: &mut reqwest::Response, n: usize) -> Vec<(u64, String, Value)> {
    let mut buf = String::new();
    let mut out = vec![];
    while out.len() < n {
        let chunk = tokio::time::timeout(Duration::from_secs(5), r.chunk())
            .await
            .unwrap_or_else(|_| panic!("only {} events arrived: {out:?}", out.len()))
            .unwrap()
            .expect("the stream goes on");
        buf.push_str(std::str::from_utf8(&chunk).unwrap());
        while let Some(end) = buf.find("\n\n") {
            let frame: String = buf.drain(..end + 2).collect();
            let (mut id, mut event, mut data) = (None, None, None);
            for line in frame.lines() {
                if let Some(v) = line.strip_prefix("id: ") {
                    id = Some(v.parse::<u64>().unwrap());
                } else if let Some(v) = line.strip_prefix("event: ") {
                    event = Some(v.to_string());
                } else if let Some(v) = line.strip_prefix("data: ") {
                    data = Some(serde_json::from_str::<Value>(v).unwrap());
                }
            }
            if let (Some(id), Some(event), Some(data)) = (id, event, data) {
                out.push((id, event, data));
            }
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn events_report_status_changes_and_progress_in_order() {
    let app = spawn_app().await;
    let reader = app.token("reader").await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let r = app
        .client
        .get(app.url("/api/v1/events"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    let mut stream = app
        .client
        .get(app.url("/api/v1/events"))
        .bearer_auth(&reader)
        .send()
        .await
        .unwrap();
    assert_eq!(stream.status(), StatusCode::OK);
    assert!(stream.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));

    let chain = app.submit(spec("events", &["L"])).await;
    let chain_id = chain["id"].as_str().unwrap();
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let (l, stage_id) = (
        g["lease_id"].as_str().unwrap(),
        g["stage_id"].as_str().unwrap(),
    );
    let points: Vec<_> = (0..3)
        .map(|i| json!({"iteration": i * 10, "key": "loss", "value": 1.0}))
        .collect();
    app.post(
        &format!("/api/v1/leases/{l}/metrics"),
        &wt,
        json!({ "points": points }),
    )
    .await;
    app.post_empty(&format!("/api/v1/leases/{l}/complete"), &wt)
        .await;

    let events = read_events(&mut stream, 6).await;
    let ids: Vec<u64> = events.iter().map(|e| e.0).collect();
    assert!(ids.windows(2).all(|w| w[1] == w[0] + 1), "{ids:?}");
    let seen: Vec<(String, String)> = events
        .iter()
        .map(|(id, kind, data)| {
            assert_eq!(data["id"], *id, "the data carries the id too");
            assert_eq!(data["type"], kind.as_str());
            assert_eq!(data["chain_id"], chain_id);
            if kind != "chain" {
                assert_eq!(data["stage_id"], stage_id);
            }
            let what = match kind.as_str() {
                "progress" => data["iteration"].to_string(),
                _ => data["status"].as_str().unwrap().to_string(),
            };
            (kind.clone(), what)
        })
        .collect();
    let expected: Vec<(String, String)> = [
        ("chain", "queued"),
        ("stage", "running"),
        ("chain", "running"),
        ("progress", "20"),
        ("stage", "succeeded"),
        ("chain", "succeeded"),
    ]
    .iter()
    .map(|(a, b)| (a.to_string(), b.to_string()))
    .collect();
    assert_eq!(seen, expected);
    assert_eq!(events[1].2["attempt"], 1);
    assert_eq!(events[3].2["points"], 3);
    assert_eq!(events[3].2["lease_id"], l);
}

fn sample(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' '))
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
        .parse()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prometheus_metrics_count_the_queue_leases_expiries_durations_and_points() {
    let dir = std::sync::Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.lease_duration = Duration::from_millis(1000)).await;
    let reader = app.token("reader").await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    let r = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    let scrape = || async {
        let r = app
            .client
            .get(app.url("/metrics"))
            .bearer_auth(&reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        assert!(r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/plain; version=0.0.4"));
        r.text().await.unwrap()
    };
    let text = scrape().await;
    assert!(text.contains("# TYPE icod_lease_expiries_total counter"));
    assert!(text.contains("# TYPE icod_stage_duration_seconds summary"));
    assert_eq!(sample(&text, "icod_queue_depth"), 0.0);
    assert_eq!(sample(&text, "icod_metric_points_total"), 0.0);

    // Two chains of three stages (distinct seeds, so the cache merges nothing): six queued, the
    // two S1s ready.
    for seed in [1, 2] {
        let mut s = spec(&format!("c{seed}"), &["L", "B"]);
        s["dataset"]["synthetic"]["seed"] = json!(seed);
        app.submit(s).await;
    }
    let text = scrape().await;
    assert_eq!(sample(&text, "icod_queue_depth"), 6.0, "s1, s2, s3 each");
    assert_eq!(sample(&text, "icod_ready_stages"), 2.0);
    assert_eq!(sample(&text, "icod_live_leases"), 0.0);

    // One lease left to expire; one run to success with 5 points.
    let lost = app.lease(&wt, &w, 1).await.unwrap();
    let g = app.lease(&wt, &w, 1).await.unwrap();
    assert_ne!(lost["stage_id"], g["stage_id"]);
    let text = scrape().await;
    assert_eq!(sample(&text, "icod_live_leases"), 2.0);
    assert_eq!(sample(&text, "icod_queue_depth"), 4.0);
    let l = g["lease_id"].as_str().unwrap();
    let points: Vec<_> = (0..5)
        .map(|i| json!({"iteration": i, "key": "loss", "value": 1.0}))
        .collect();
    app.post(
        &format!("/api/v1/leases/{l}/metrics"),
        &wt,
        json!({ "points": points }),
    )
    .await;
    // The lost lease expires at 1 s; the kept one is heartbeaten past it (with slack for a
    // busy machine).
    tokio::time::sleep(Duration::from_millis(600)).await;
    let r = app
        .post_empty(&format!("/api/v1/leases/{l}/heartbeat"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK);
    tokio::time::sleep(Duration::from_millis(600)).await;
    let r = app
        .post_empty(&format!("/api/v1/leases/{l}/complete"), &wt)
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    // The sweeper runs every 100 ms.
    tokio::time::sleep(Duration::from_millis(300)).await;

    let text = scrape().await;
    assert_eq!(sample(&text, "icod_lease_expiries_total"), 1.0);
    assert_eq!(sample(&text, "icod_live_leases"), 0.0);
    assert_eq!(
        sample(&text, "icod_queue_depth"),
        5.0,
        "the lost stage is back"
    );
    assert_eq!(sample(&text, "icod_metric_points_total"), 5.0);
    assert_eq!(sample(&text, "icod_stage_duration_seconds_count"), 1.0);
    let took = sample(&text, "icod_stage_duration_seconds_sum");
    assert!((1.0..10.0).contains(&took), "{took}");
    assert_eq!(sample(&text, "icod_cached_stages_total"), 0.0);
}
