//! Checkpoints: verified uploads, content addressing, lineage, verified downloads, resume.

use std::sync::Arc;
use std::time::Duration;

use reqwest::StatusCode;

use crate::helpers::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn checkpoints_are_content_addressed_with_lineage_and_verified_on_download() {
    let app = spawn_app().await;
    let wt = app.token("worker").await;
    let reader = app.token("reader").await;
    let w = app.register(&wt, "w").await;
    app.submit(spec("ck", &["L", "B"])).await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    let l1 = g["lease_id"].as_str().unwrap().to_string();
    let bytes: Vec<u8> = (0..200_000u32).map(|i| (i % 251) as u8).collect();
    let sha = sha256_hex(&bytes);
    let best = app
        .put_checkpoint(&wt, &l1, "best", "L", &sha, bytes.clone())
        .await;
    assert_eq!(best.status, StatusCode::CREATED, "{:?}", best.body);
    assert_eq!(best.body["sha256"], sha.as_str());
    assert_eq!(best.body["size"], 200_000);
    assert_eq!(best.body["attempt"], 1);
    // The same bytes again (as `last`): a second row, one blob.
    let last = app
        .put_checkpoint(&wt, &l1, "last", "L", &sha, bytes.clone())
        .await;
    assert_eq!(last.status, StatusCode::CREATED);
    let blobs = app.files_under("blobs");
    assert_eq!(blobs.len(), 1);
    assert!(
        blobs[0].ends_with(format!("{}/{}", &sha[..2], &sha[2..])),
        "{blobs:?}"
    );
    assert!(app.files_under("tmp").is_empty());

    let l1c = app
        .post_empty(&format!("/api/v1/leases/{l1}/complete"), &wt)
        .await;
    assert_eq!(l1c.status, StatusCode::OK);
    let g2 = app.lease(&wt, &w, 1).await.unwrap();
    let inputs = g2["inputs"].as_array().unwrap();
    assert_eq!(
        inputs.len(),
        1,
        "one model, its best checkpoint: {inputs:?}"
    );
    assert_eq!(inputs[0]["id"], best.body["id"]);
    let best_id = best.body["id"].as_str().unwrap();
    let detail = app
        .get(&format!("/api/v1/checkpoints/{best_id}"), &reader)
        .await
        .body;
    assert_eq!(detail["stage_id"], g["stage_id"]);
    assert_eq!(detail["consumers"][0]["stage_id"], g2["stage_id"]);
    assert_eq!(detail["consumers"][0]["lease_id"], g2["lease_id"]);
    let listed = app
        .get(
            &format!(
                "/api/v1/stages/{}/checkpoints",
                g["stage_id"].as_str().unwrap()
            ),
            &reader,
        )
        .await
        .body;
    assert_eq!(listed.as_array().unwrap().len(), 2);

    let r = app
        .client
        .get(app.url(&format!("/api/v1/checkpoints/{best_id}/blob")))
        .bearer_auth(&reader)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()["x-icod-sha256"], sha.as_str());
    assert_eq!(r.bytes().await.unwrap().to_vec(), bytes);

    // Bytes that rot on disk are not served as if they were fine.
    let mut rotten = bytes.clone();
    rotten[1000] ^= 0xff;
    std::fs::write(&blobs[0], &rotten).unwrap();
    let r = app
        .client
        .get(app.url(&format!("/api/v1/checkpoints/{best_id}/blob")))
        .bearer_auth(&reader)
        .send()
        .await
        .unwrap();
    let body = r.bytes().await;
    assert!(body.is_err(), "the download is cut short, not completed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_attempt_resumes_from_the_newest_resume_checkpoint() {
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let app = spawn_app_with(dir, |c| c.lease_duration = Duration::from_secs(1)).await;
    let wt = app.token("worker").await;
    let w = app.register(&wt, "w").await;
    app.submit(spec("resume", &["L"])).await;
    let g = app.lease(&wt, &w, 1).await.unwrap();
    assert_eq!(g["resume"], serde_json::json!([]));
    let l = g["lease_id"].as_str().unwrap();
    let key = app.worker_key(&w);
    let mut newest = None;
    for step in [50u8, 100] {
        let at = Upload {
            key: Some(&key),
            iteration: step.into(),
            sha256: None,
        };
        let r = app
            .put_checkpoint_as(&wt, at, l, "resume", "L", vec![step; 1000])
            .await;
        assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.body);
        assert_eq!(r.body["iteration"], step);
        newest = Some(r.body["id"].clone());
    }
    let g2 = app.lease(&wt, &w, 5).await.expect("requeued after expiry");
    assert_eq!(g2["attempt"], 2);
    assert_eq!(g2["resume_iteration"], 100);
    assert_eq!(g2["resume"][0]["id"], newest.unwrap());
    assert_eq!(g2["resume"].as_array().unwrap().len(), 1, "no best yet");
}
