//! The worker's one-step entry point (`WorkerOptions::once`) in this process against an
//! in-process server: it leases the one stage there is, trains it, reports its metrics and
//! checkpoints, completes it, and returns.

use std::time::Duration;

use icod_api::checkpoint::CheckpointKind;
use icod_api::status::{ChainStatus, StageStatus};
use icod_server::{Application, Config};
use icod_worker::{run_worker, Client, WorkerOptions};
use serde_json::json;
use tokio_util::sync::CancellationToken;

const ADMIN: &str = "one-step-admin-token";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_step_leases_trains_reports_and_completes_a_stage() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config {
        bind: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.path().join("server"),
        admin_token: Some(ADMIN.to_string()),
        ..Config::default()
    };
    let app = Application::build(config).await.expect("the server builds");
    let base = format!("http://{}", app.local_addr());
    let stop = CancellationToken::new();
    let served = tokio::spawn(app.run_until(stop.clone().cancelled_owned()));

    let http = reqwest::Client::new();
    let token: serde_json::Value = http
        .post(format!("{base}/api/v1/tokens"))
        .bearer_auth(ADMIN)
        .json(&json!({"name": "one step", "role": "worker"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let worker_token = token["token"].as_str().expect("a worker token").to_string();
    let admin = Client::new(&base, ADMIN).unwrap();
    let spec = json!({
        "name": "one step",
        "dataset": {"synthetic": {"seed": 3, "houses": 3, "unseen_houses": 1,
                                  "paths_per_house": 8}},
        "models": {"L": {"preset": "tiny-s"}},
        "chain": ["L"],
        "s1": {"iterations": 3, "batch_size": 4, "eval_every": 2, "eval_episodes": 8,
               "resume_every": 2, "seed": 5},
    });
    let chain = admin.submit(&spec).await.expect("the chain is accepted");

    let opts = WorkerOptions {
        server: base.clone(),
        token: worker_token,
        name: "in-process".into(),
        cache: dir.path().join("worker"),
        data_root: dir.path().to_path_buf(),
        once: true,
        poll_wait: Duration::from_secs(5),
        labels: Default::default(),
    };
    tokio::time::timeout(
        Duration::from_secs(300),
        run_worker(opts, CancellationToken::new()),
    )
    .await
    .expect("one stage, then it returns")
    .expect("the worker ran");

    let detail = admin.chain(&chain.chain.id).await.unwrap();
    assert_eq!(detail.chain.status, ChainStatus::Succeeded);
    let stage = &detail.stages[0];
    assert_eq!((stage.status, stage.attempt), (StageStatus::Succeeded, 1));
    let metrics = admin
        .stage_metrics(&stage.id, &["loss", "val_unseen/sr", "L/fps"], 100)
        .await
        .unwrap();
    assert_eq!(metrics.series["loss"].iterations, [1, 2, 3]);
    assert_eq!(metrics.series["val_unseen/sr"].iterations, [2, 3]);
    assert!(
        metrics.series["L/fps"].values[0] > 0.0,
        "the worker timed the model"
    );
    let checkpoints = admin.stage_checkpoints(&stage.id).await.unwrap();
    let kinds: Vec<CheckpointKind> = checkpoints.iter().map(|c| c.kind).collect();
    for kind in [
        CheckpointKind::Resume,
        CheckpointKind::Best,
        CheckpointKind::Last,
    ] {
        assert!(kinds.contains(&kind), "{kind} in {kinds:?}");
    }
    let last = checkpoints
        .iter()
        .find(|c| c.kind == CheckpointKind::Last)
        .unwrap();
    assert_eq!(last.iteration, Some(3));
    // The report names the checkpoint the chain hands on, scored at its iteration.
    let report = admin.chain_report(&chain.chain.id).await.unwrap().report;
    let row = &report.models[0];
    assert_eq!(row.model, "L");
    assert!(row.val_unseen.is_some(), "{row:?}");

    stop.cancel();
    served.await.unwrap().unwrap();
}
