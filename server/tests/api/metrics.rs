//! Metrics: points stored once per lease, key and iteration (packed a row per batch and key),
//! downsampled reads that keep the first and last point.

use reqwest::StatusCode;
use serde_json::json;

use crate::helpers::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn series_are_downsampled_to_max_points_keeping_first_and_last() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    app.submit(spec("m", &["L"])).await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let (l, stage) = (
        g["lease_id"].as_str().unwrap(),
        g["stage_id"].as_str().unwrap(),
    );
    for batch in 0..4 {
        let points: Vec<_> = (0..250)
            .map(|i| {
                let it = batch * 250 + i;
                json!({"iteration": it, "key": "loss", "value": 10.0 - it as f64 / 100.0})
            })
            .collect();
        let r = app
            .post(
                &format!("/api/v1/leases/{l}/metrics"),
                &wt,
                json!({ "points": points }),
            )
            .await;
        assert_eq!(r.status, StatusCode::OK);
        assert_eq!(r.body["stored"], 250);
    }
    let sr: Vec<_> = (0..3)
        .map(|i| json!({"iteration": i * 100, "key": "val_unseen/sr", "value": 0.1 * i as f64}))
        .collect();
    app.post(
        &format!("/api/v1/leases/{l}/metrics"),
        &wt,
        json!({ "points": sr }),
    )
    .await;
    assert_eq!(app.counts().await["metrics"], 1003);

    let r = app
        .get(
            &format!("/api/v1/stages/{stage}/metrics?keys=loss&max_points=50"),
            ADMIN,
        )
        .await;
    assert_eq!(r.status, StatusCode::OK);
    let loss = &r.body["series"]["loss"];
    let its = loss["iterations"].as_array().unwrap();
    assert_eq!(its.len(), 50);
    assert_eq!(loss["values"].as_array().unwrap().len(), 50);
    assert_eq!(its[0], 0);
    assert_eq!(its[49], 999);
    // N.B. serde_json's default float parsing can be one ulp off; compare with a tolerance.
    let last = loss["values"][49].as_f64().unwrap();
    assert!((last - (10.0 - 999.0 / 100.0)).abs() < 1e-12, "{last}");
    assert_eq!(loss["total"], 1000);
    assert!(
        r.body["series"].get("val_unseen/sr").is_none(),
        "only the keys asked for"
    );

    let all = app
        .get(
            &format!("/api/v1/stages/{stage}/metrics?max_points=2"),
            ADMIN,
        )
        .await
        .body;
    assert_eq!(all["series"]["loss"]["iterations"], json!([0, 999]));
    assert_eq!(
        all["series"]["val_unseen/sr"]["iterations"],
        json!([0, 200])
    );
    let few = app
        .get(
            &format!("/api/v1/stages/{stage}/metrics?keys=val_unseen/sr,nothing"),
            ADMIN,
        )
        .await
        .body;
    assert_eq!(
        few["series"]["val_unseen/sr"]["iterations"],
        json!([0, 100, 200]),
        "fewer points than the bound: all"
    );
    assert_eq!(few["series"]["nothing"]["total"], 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resent_batch_is_not_stored_twice() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    app.submit(spec("resend", &["L"])).await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let l = g["lease_id"].as_str().unwrap();
    let batch = |from: i64| {
        let points: Vec<_> = (from..from + 10)
            .map(|it| json!({"iteration": it, "key": "loss", "value": it as f64}))
            .collect();
        json!({ "points": points })
    };
    let path = format!("/api/v1/leases/{l}/metrics");
    let r = app.post(&path, &wt, batch(0)).await;
    assert_eq!(r.body["stored"], 10);
    // The same batch again (its answer was lost), then one overlapping it by half.
    let r = app.post(&path, &wt, batch(0)).await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.body["stored"], 0);
    let r = app.post(&path, &wt, batch(5)).await;
    assert_eq!(r.body["stored"], 5);
    assert_eq!(app.counts().await["metrics"], 15);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_larger_than_one_statement_is_stored_whole_and_once() {
    // More points than one INSERT writes (1000), some of them already stored and some twice
    // in the batch itself: each is stored once, with its own value.
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    app.submit(spec("big batch", &["L"])).await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let l = g["lease_id"].as_str().unwrap();
    let sid = g["stage_id"].as_str().unwrap();
    let path = format!("/api/v1/leases/{l}/metrics");
    let point = |it: i64| json!({"iteration": it, "key": "loss", "value": 0.5 + it as f64 / 3.0});
    let first: Vec<_> = (0..100).map(point).collect();
    assert_eq!(
        app.post(&path, &wt, json!({ "points": first })).await.body["stored"],
        100
    );
    let mut big: Vec<_> = (50..2550).map(point).collect();
    big.push(point(2000));
    let r = app.post(&path, &wt, json!({ "points": big })).await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(
        r.body["stored"], 2450,
        "2550 − 100 already there − 1 repeated"
    );
    assert_eq!(app.counts().await["metrics"], 2550);
    let series = app
        .get(
            &format!("/api/v1/stages/{sid}/metrics?keys=loss&max_points=5000"),
            ADMIN,
        )
        .await
        .body;
    let values = series["series"]["loss"]["values"].as_array().unwrap();
    let iterations = series["series"]["loss"]["iterations"].as_array().unwrap();
    assert_eq!(values.len(), 2550);
    for (it, v) in iterations.iter().zip(values) {
        let it = it.as_i64().unwrap();
        assert_eq!(v.as_f64().unwrap(), 0.5 + it as f64 / 3.0, "iteration {it}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_point_inside_a_stored_batch_s_range_is_stored_and_keys_are_kept_apart() {
    // Points are stored a row per batch and key (`metric_packs`): a later batch may fall
    // between the iterations of an earlier one, or repeat one of them under another key.
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    app.submit(spec("gaps", &["L"])).await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let l = g["lease_id"].as_str().unwrap();
    let sid = g["stage_id"].as_str().unwrap();
    let path = format!("/api/v1/leases/{l}/metrics");
    let point =
        |it: i64, key: &str, value: f64| json!({"iteration": it, "key": key, "value": value});
    let r = app
        .post(
            &path,
            &wt,
            json!({ "points": [point(1, "loss", 1.0), point(5, "loss", 5.0)] }),
        )
        .await;
    assert_eq!(r.body["stored"], 2);
    let r = app
        .post(
            &path,
            &wt,
            json!({ "points": [point(3, "loss", 3.0), point(5, "loss", 50.0),
                               point(5, "val_unseen/sr", 0.25)] }),
        )
        .await;
    assert_eq!(
        r.body["stored"], 2,
        "3 and the new key's 5; loss at 5 was stored"
    );
    let series = app
        .get(&format!("/api/v1/stages/{sid}/metrics"), ADMIN)
        .await
        .body;
    assert_eq!(series["series"]["loss"]["iterations"], json!([1, 3, 5]));
    assert_eq!(series["series"]["loss"]["values"], json!([1.0, 3.0, 5.0]));
    assert_eq!(series["series"]["val_unseen/sr"]["iterations"], json!([5]));
    assert_eq!(series["series"]["val_unseen/sr"]["values"], json!([0.25]));
    assert_eq!(app.counts().await["metrics"], 4);
}
