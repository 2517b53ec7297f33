//! Placement by capability (issue 19): a stage whose `[placement]` requirements no worker
//! meets stays queued, says why on the API, the dashboard and in `icod chain`, and goes to the
//! first worker that meets them; requirements never enter a stage's config or cache key.

use reqwest::StatusCode;
use serde_json::json;

use crate::helpers::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stage_needing_a_label_no_worker_has_waits_with_its_reason_until_one_joins() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let mut s = spec("placed", &["L", "B"]);
    s["placement"] = json!({
        "s1": { "cores": ">=4" },
        "models": { "L": { "label": "big" } },
    });
    let chain = app.submit(s).await;
    let id = chain["id"].as_str().unwrap();
    let s1 = stage_named(&chain, "s1:L");
    assert_eq!(
        s1["requires"],
        json!([
            { "key": "cores", "op": "ge", "value": "4" },
            { "key": "label", "op": "has", "value": "big" },
        ])
    );
    assert!(s1["config"].get("placement").is_none());
    // S2 loads L as its teacher: it needs the label too, but not S1's cores.
    assert_eq!(
        stage_named(&chain, "s2:L>B")["requires"],
        json!([{ "key": "label", "op": "has", "value": "big" }])
    );

    // A worker with neither is not granted it, and the chain says why.
    let small = app
        .register_as(&wt, json!({ "name": "small", "cores": 2 }))
        .await;
    assert_eq!(small.status, StatusCode::CREATED, "{:?}", small.body);
    let small = small.body["id"].as_str().unwrap().to_string();
    assert!(app.lease(&wt, &small, 1).await.is_none());
    let why = "waiting for a worker with cores >= 4, label big: no registered worker matches \
               (small lacks cores >= 4, label big)";
    let detail = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    assert_eq!(stage_named(&detail, "s1:L")["status"], "queued");
    assert_eq!(stage_named(&detail, "s1:L")["waiting"], why);
    // S2 is not ready (S1 has not run): it waits on S1, not on a worker.
    assert!(stage_named(&detail, "s2:L>B").get("waiting").is_none());
    let (_, page) = html(&app, &format!("/chains/{id}"), Some(ADMIN)).await;
    assert!(page.contains("needs cores &gt;= 4, label big"), "{page}");
    assert!(
        page.contains("(small lacks cores &gt;= 4, label big)"),
        "{page}"
    );

    // A worker with the label but too few cores is still not it; one with both takes it.
    let labelled = app
        .register_as(
            &wt,
            json!({ "name": "labelled", "cores": 2, "labels": { "big": "" } }),
        )
        .await
        .body["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(app.lease(&wt, &labelled, 0).await.is_none());
    let big = app
        .register_as(
            &wt,
            json!({ "name": "big", "cores": 8, "labels": { "big": "", "rack": "b" } }),
        )
        .await;
    assert_eq!(big.status, StatusCode::CREATED, "{:?}", big.body);
    assert_eq!(big.body["labels"], json!({ "big": "", "rack": "b" }));
    let big = big.body["id"].as_str().unwrap().to_string();
    let grant = app
        .lease(&wt, &big, 1)
        .await
        .expect("the matching worker is granted S1");
    assert_eq!(grant["stage"], "s1:L");
    let detail = app.get(&format!("/api/v1/chains/{id}"), ADMIN).await.body;
    assert_eq!(stage_named(&detail, "s1:L")["status"], "running");
    assert!(stage_named(&detail, "s1:L").get("waiting").is_none());
    let workers = app.get("/api/v1/workers", ADMIN).await.body;
    let listed = workers
        .as_array()
        .unwrap()
        .iter()
        .find(|w| w["name"] == "big")
        .unwrap();
    assert_eq!(listed["labels"], json!({ "big": "", "rack": "b" }));
    let (_, page) = html(&app, "/workers", Some(ADMIN)).await;
    assert!(page.contains("<td>big rack=b</td>"), "{page}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stages_without_requirements_go_to_any_worker_and_keep_their_cache_key() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    // An older chain whose S1 needs a label, a newer one needing nothing, same stage config.
    let mut placed = spec("placed", &["L"]);
    placed["placement"] = json!({ "s1": { "rack": "b" } });
    let placed = app.submit(placed).await;
    let plain = app.submit(spec("plain", &["L"])).await;
    let (a, b) = (stage_named(&placed, "s1:L"), stage_named(&plain, "s1:L"));
    assert!(a["cache_key"].is_string());
    assert_eq!(
        a["cache_key"], b["cache_key"],
        "placement is not in the cache key"
    );
    assert_eq!(a["config"], b["config"]);
    assert!(b.get("requires").is_none());

    // A worker in another rack skips the older chain's S1 and gets the newer one's.
    let w = app
        .register_as(&wt, json!({ "name": "rack-a", "labels": { "rack": "a" } }))
        .await
        .body["id"]
        .as_str()
        .unwrap()
        .to_string();
    let grant = app.lease(&wt, &w, 1).await.expect("a stage anyone may run");
    assert_eq!(grant["chain_id"], plain["id"]);
    assert!(app.lease(&wt, &w, 0).await.is_none());
}

#[tokio::test]
async fn bad_placement_and_bad_labels_are_refused_naming_the_field() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    for (placement, field, message) in [
        (
            json!({ "models": { "X": { "label": "big" } } }),
            "placement.models.X",
            "names no model of [models] (defined: L)",
        ),
        (
            json!({ "s3": { "cores": "lots" } }),
            "placement.s3.cores",
            "\"lots\" is not a whole number (write e.g. \">=8\" or 8)",
        ),
    ] {
        let mut s = spec("bad", &["L"]);
        s["placement"] = placement;
        let r = app.post("/api/v1/chains", ADMIN, s).await;
        assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY, "{:?}", r.body);
        assert_eq!(r.body["error"]["field"], field);
        assert_eq!(
            r.body["error"]["message"],
            format!("{field}: {message}"),
            "{:?}",
            r.body
        );
    }
    let r = app
        .register_as(&wt, json!({ "name": "liar", "labels": { "cores": "64" } }))
        .await;
    assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY, "{:?}", r.body);
    assert_eq!(r.body["error"]["field"], "labels.cores");
    let r = app
        .register_as(&wt, json!({ "name": "odd", "labels": { "a b": "" } }))
        .await;
    assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY, "{:?}", r.body);
    assert_eq!(r.body["error"]["field"], "labels.a b");
    assert_eq!(app.counts().await["chains"], 0, "nothing was stored");
    assert_eq!(app.counts().await["workers"], 0);
}
