//! Weights uploaded to start a model from (issue 18): verified uploads, the spec's `init`
//! resolved at submission, and the grant that names the weights to the worker.

use reqwest::StatusCode;
use serde_json::{json, Value};

use crate::helpers::*;

/// Uploads `bytes` as weights named `name`, announcing `sha256`, with `token`.
async fn upload(app: &TestApp, token: &str, name: &str, sha256: &str, bytes: Vec<u8>) -> Reply {
    let req = app
        .client
        .post(app.url(&format!("/api/v1/weights?name={name}&sha256={sha256}")))
        .bearer_auth(token)
        .body(bytes);
    reply(req.send().await.expect("request sent")).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploaded_weights_are_verified_stored_once_and_served_back() {
    let app = spawn_app().await;
    let bytes: Vec<u8> = (0..50_000u32).map(|i| (i % 241) as u8).collect();
    let sha = sha256_hex(&bytes);
    let r = upload(&app, ADMIN, "teacher.safetensors", &sha, bytes.clone()).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
    assert_eq!(r.body["sha256"], sha.as_str());
    assert_eq!(r.body["size"], 50_000);
    assert_eq!(r.body["name"], "teacher.safetensors");
    let id = r.body["id"].as_str().unwrap().to_string();
    let reader = app.token("reader").await;
    let detail = app.get(&format!("/api/v1/weights/{id}"), &reader).await;
    assert_eq!(detail.body, r.body);
    let blob = app
        .client
        .get(app.url(&format!("/api/v1/weights/{id}/blob")))
        .bearer_auth(&reader)
        .send()
        .await
        .unwrap();
    assert_eq!(blob.headers()["x-icod-sha256"], sha.as_str());
    assert_eq!(blob.bytes().await.unwrap().to_vec(), bytes);
    assert_eq!(app.files_under("blobs").len(), 1);
    assert!(app.files_under("tmp").is_empty());

    // A body that does not hash to the announced sha256 is refused and leaves nothing.
    let other = sha256_hex(b"something else");
    let r = upload(&app, ADMIN, "bad.safetensors", &other, bytes.clone()).await;
    assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY, "{:?}", r.body);
    assert_eq!(r.body["error"]["field"], "sha256");
    assert_eq!(app.counts().await["weights"], 1);
    assert!(app.files_under("tmp").is_empty());
    // Bad names and hashes, and callers that may not submit chains.
    let r = upload(&app, ADMIN, "", &sha, bytes.clone()).await;
    assert!(r.status.is_client_error(), "{r:?}");
    let r = upload(&app, ADMIN, "a", "abc", bytes.clone()).await;
    assert_eq!(r.body["error"]["field"], "sha256", "{r:?}");
    let wt = app.token("worker").await;
    let r = upload(&app, &wt, "a", &sha, bytes).await;
    assert_eq!(r.status, StatusCode::FORBIDDEN, "{r:?}");
    let r = app
        .get(
            "/api/v1/weights/00000000-0000-7000-8000-000000000000",
            &reader,
        )
        .await;
    assert_eq!(r.status, StatusCode::NOT_FOUND);
}

/// A two-model chain whose `model` starts from `init`; S1 trains nothing when it is L.
fn init_spec(model: &str, init: &str) -> Value {
    let mut s = spec("init", &["L", "B"]);
    s["models"][model]["init"] = json!(init);
    if model == "L" {
        s["s1"]["iterations"] = json!(0);
    }
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn init_names_stored_weights_and_the_grant_of_the_model_s_first_stage_carries_them() {
    let app = spawn_app().await;
    // Nothing by that id, or not an id at all: 422 naming the field, no chain stored.
    for init in [
        "00000000-0000-7000-8000-000000000000",
        "teacher.safetensors",
    ] {
        let r = app
            .post("/api/v1/chains", ADMIN, init_spec("L", init))
            .await;
        assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY, "{:?}", r.body);
        assert_eq!(r.body["error"]["field"], "models.L.init", "{:?}", r.body);
    }
    assert_eq!(app.counts().await["chains"], 0);

    let bytes = b"weights of B".to_vec();
    let sha = sha256_hex(&bytes);
    let w = upload(&app, ADMIN, "b.safetensors", &sha, bytes).await.body;
    let id = w["id"].as_str().unwrap();
    let chain = app.submit(init_spec("B", id)).await;
    assert_eq!(chain["stages"].as_array().unwrap().len(), 3);
    let wt = app.token("worker").await;
    let worker = app.register(&wt, "w").await;
    // S1 of L: L has no init, so its grant names none.
    let g = app.lease(&wt, &worker, 1).await.unwrap();
    assert!(g.get("init").is_none(), "{g}");
    let lease = g["lease_id"].as_str().unwrap();
    let best = app
        .put_checkpoint(&wt, lease, "best", "L", &sha256_hex(b"L"), b"L".to_vec())
        .await;
    assert_eq!(best.status, StatusCode::CREATED);
    app.post_empty(&format!("/api/v1/leases/{lease}/complete"), &wt)
        .await;
    // S2 creates B: its grant names the uploaded weights and where to fetch them.
    let g = app.lease(&wt, &worker, 1).await.unwrap();
    assert_eq!(g["stage"], "s2:L>B");
    assert_eq!(
        g["init"],
        json!([{
            "model": "B",
            "id": id,
            "sha256": sha,
            "size": 12,
            "blob": format!("/api/v1/weights/{id}/blob"),
        }])
    );
}
