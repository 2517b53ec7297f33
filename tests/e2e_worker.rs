//! The whole system as a lab runs it: `icod server`, two `icod worker` processes and the client
//! commands, all the real binary on loopback.

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::*;
use icod_api::checkpoint::CheckpointKind;
use icod_api::spec::{ChainSpec, StageKind};
use icod_api::stage::StageConfig;
use icod_api::views::MetricsReply;

const ADMIN: &str = "e2e-worker-test-admin";

/// The server as these tests run it: a 6 s lease, so a heartbeat every 2 s.
fn start_server(data: &Path) -> (Proc, String) {
    start_server_on("127.0.0.1:0", data, ADMIN, &["--lease-seconds", "6"])
}

/// All four models, so the chain has all seven stages. Every validation covers the whole split
/// (64 episodes is more than it has), so `icod eval checkpoint` sees the same episodes.
fn seven_stage_spec() -> String {
    let spec = TINY
        .replace(r#"chain = ["L", "S"]"#, r#"chain = ["L", "B", "M", "S"]"#)
        .replace(
            "[models.S]",
            "[models.B]\npreset = \"tiny-s\"\n\n[models.M]\npreset = \"tiny-s\"\n\n[models.S]",
        )
        .replace("eval_episodes = 6", "eval_episodes = 64");
    assert!(spec.contains("[models.M]") && spec.contains(r#""B", "M""#));
    spec
}

/// The iteration of the first validation with the highest SR + SPL on val_unseen, from the
/// stored points: the rule the runners use to pick a best checkpoint, applied independently.
fn best_validation(reply: &MetricsReply, prefix: &str) -> (i64, f64, f64) {
    let sr = &reply.series[&format!("{prefix}val_unseen/sr")];
    let spl = &reply.series[&format!("{prefix}val_unseen/spl")];
    assert_eq!(sr.iterations, spl.iterations);
    let mut best = (sr.iterations[0], sr.values[0], spl.values[0]);
    for i in 1..sr.values.len() {
        if sr.values[i] + spl.values[i] > best.1 + best.2 {
            best = (sr.iterations[i], sr.values[i], spl.values[i]);
        }
    }
    best
}

#[test]
fn two_workers_run_all_seven_stages_and_the_fetched_student_scores_as_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server(&data);
    let worker_token = worker_token(&data);
    let (_w1, log1) = start_worker(&url, &worker_token, "w1", tmp.path());
    let (_w2, log2) = start_worker(&url, &worker_token, "w2", tmp.path());

    let spec_text = seven_stage_spec();
    let spec_file = tmp.path().join("tiny.toml");
    std::fs::write(&spec_file, &spec_text).unwrap();
    let id = submit(&spec_file, &url, ADMIN);
    let rows = wait_for_chain(
        &url,
        ADMIN,
        &id,
        7,
        Duration::from_secs(300),
        &[&log1, &log2],
    );
    let names: Vec<&str> = rows.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        ["s1:L", "s2:L>B", "s3:L<>B", "s4:B>M", "s3:B<>M", "s4:M>S", "s3:M<>S"]
    );
    // Both workers took part.
    for log in [&log1, &log2] {
        let text = strip_ansi(&std::fs::read_to_string(log).unwrap());
        assert!(text.contains("stage leased"), "{text}");
    }

    let listed = ok(
        run(&["chains", "--server", &url, "--token", ADMIN]),
        "icod chains",
    );
    assert!(listed.contains(&id), "{listed}");

    // The server's refusals are shown as its message, with exit code 2.
    let missing = run(&[
        "chain",
        "00000000-0000-7000-8000-000000000000",
        "--server",
        &url,
        "--token",
        ADMIN,
    ]);
    assert_eq!(missing.status.code(), Some(2));
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(err.contains("no chain with id"), "{err}");
    let forbidden = run(&[
        "submit",
        spec_file.to_str().unwrap(),
        "--server",
        &url,
        "--token",
        &worker_token,
    ]);
    assert_eq!(forbidden.status.code(), Some(2));
    let err = String::from_utf8_lossy(&forbidden.stderr);
    assert!(err.contains("admin"), "{err}");

    // `icod report`'s models table against the stored validation points.
    let report = ok(
        run(&[
            "report", &id, "--format", "json", "--server", &url, "--token", ADMIN,
        ]),
        "icod report",
    );
    let report: serde_json::Value = serde_json::from_str(&report).unwrap();
    let models = report["models"].as_array().unwrap();
    let model_names: Vec<&str> = models
        .iter()
        .map(|m| m["model"].as_str().unwrap())
        .collect();
    assert_eq!(model_names, ["L", "B", "M", "S"], "{report}");
    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let rt = runtime();
    let detail = rt.block_on(client.chain(&id)).unwrap();
    for m in models {
        let name = m["model"].as_str().unwrap();
        let stage = detail
            .stages
            .iter()
            .find(|s| s.name == m["stage"].as_str().unwrap())
            .unwrap_or_else(|| panic!("{name}: no stage {}", m["stage"]));
        let prefix = if stage.kind == icod_api::spec::StageKind::S1 {
            String::new()
        } else {
            format!("{name}/")
        };
        let stored = rt
            .block_on(client.stage_metrics(&stage.id, &[], 100_000))
            .unwrap();
        let (_, sr, spl) = best_validation(&stored, &prefix);
        assert_eq!(m["val_unseen"]["sr"].as_f64(), Some(sr), "{name}: {m}");
        assert_eq!(m["val_unseen"]["spl"].as_f64(), Some(spl), "{name}: {m}");
    }
    // The last stage's model is where the chain's S comes from.
    assert_eq!(models[3]["stage"], "s3:M<>S");
    // After its runner, the worker timed both models of the last stage and sent their FPS and
    // size (what the dashboard shows), and the stage's peak memory, one point each at the
    // stage's last iteration.
    let last = detail.stages.iter().find(|s| s.name == "s3:M<>S").unwrap();
    let iterations = ChainSpec::from_toml(&spec_text)
        .unwrap()
        .settings(StageKind::S3)
        .iterations as i64;
    let keys = ["S/fps", "M/fps", "S/params_m", "M/params_m", "peak_rss_mib"];
    let costs = rt
        .block_on(client.stage_metrics(&last.id, &keys, 100_000))
        .unwrap();
    for key in keys {
        let s = costs
            .series
            .get(key)
            .unwrap_or_else(|| panic!("no {key}: {:?}", costs.series.keys()));
        assert_eq!(s.values.len(), 1, "{key}: {s:?}");
        assert!(s.values[0] > 0.0 && s.values[0].is_finite(), "{key}: {s:?}");
        assert_eq!(s.iterations, [iterations], "{key}");
    }

    // The fetched S, evaluated here on the same split, scores what the report says.
    let student = tmp.path().join("S.safetensors");
    fetch(&url, ADMIN, &id, "S", &student);
    let eval = ok(
        icod()
            .args(["eval", "checkpoint", "--split", "val_unseen", "--json"])
            .arg("--checkpoint")
            .arg(&student)
            .arg("--dataset")
            .arg(&spec_file)
            .env("ICOD_CACHE", tmp.path().join("eval-cache"))
            .output()
            .unwrap(),
        "icod eval checkpoint",
    );
    let summary: serde_json::Value = serde_json::from_str(eval.trim()).unwrap();
    let reported = &models[3]["val_unseen"];
    assert_eq!(summary["sr"].as_f64(), reported["sr"].as_f64(), "{summary}");
    let (a, b) = (
        summary["spl"].as_f64().unwrap(),
        reported["spl"].as_f64().unwrap(),
    );
    assert!((a - b).abs() < 1e-6, "SPL {a} here, {b} reported");

    // The config the server stored per stage is what `icod_api::stage::StageConfig` reads, and
    // it carries the spec's settings for the stage's kind.
    let spec = ChainSpec::from_toml(&spec_text).unwrap();
    for stage in &detail.stages {
        let config: StageConfig = serde_json::from_value(stage.config.clone())
            .unwrap_or_else(|e| panic!("{}: {e}\n{}", stage.name, stage.config));
        let kind = match stage.kind.as_str() {
            "s1" => StageKind::S1,
            "s2" => StageKind::S2,
            "s3" => StageKind::S3,
            "s4" => StageKind::S4,
            other => panic!("unexpected kind {other}"),
        };
        assert_eq!(&config.settings, spec.settings(kind), "{}", stage.name);
        assert_eq!(config.dataset, spec.dataset);
        assert_eq!(config.teacher, spec.models[&stage.teacher]);
        assert_eq!(config.kd.is_some(), kind != StageKind::S1);
    }
}

/// The iteration of w2's first metric batch, from its log.
fn first_reported_iteration(log: &Path) -> usize {
    let log = strip_ansi(&std::fs::read_to_string(log).unwrap());
    assert!(log.contains("resuming from a checkpoint"), "{log}");
    log.lines()
        .find(|l| l.contains("first metrics of this lease"))
        .and_then(|l| l.split("first_iteration=").nth(1))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no first iteration in the log:\n{log}"))
}

#[test]
fn a_stage_whose_worker_is_killed_resumes_on_another_worker() {
    let mut r = start_long_chain(60);
    // SIGKILL: no chance to report anything.
    r.worker.0.kill().unwrap();
    r.worker.0.wait().unwrap();
    let (_w2, log2) = start_worker(&r.url, &r.token, "w2", r.tmp.path());
    wait_for_chain(
        &r.url,
        ADMIN,
        &r.id,
        3,
        Duration::from_secs(180),
        &[&r.log, &log2],
    );
    let detail = r.rt.block_on(r.client.chain(&r.id)).unwrap();
    assert!(
        detail.stages[0].attempt >= 2,
        "S1 ended before the kill: {:?}",
        detail.stages[0]
    );
    assert_eq!(
        detail.stages[0].failures, 0,
        "a lost worker uses up no attempt"
    );
    // w2's first lease is the interrupted S1: it must have continued, not started over.
    assert!(first_reported_iteration(&log2) > 0, "w2 started S1 over");
    // The best checkpoint S1 hands on is the best validation of its surviving history, even
    // when an attempt that was killed reached it: its iteration is that validation's.
    let stored =
        r.rt.block_on(r.client.stage_metrics(&r.s1, &[], 100_000))
            .unwrap();
    let (best_iteration, _, _) = best_validation(&stored, "");
    let checkpoints = r.rt.block_on(r.client.stage_checkpoints(&r.s1)).unwrap();
    let completed = detail.stages[0].attempt;
    let handed_on: Vec<_> = checkpoints
        .iter()
        .filter(|c| c.kind == CheckpointKind::Best && c.attempt == completed)
        .collect();
    let newest = handed_on.last().unwrap_or_else(|| {
        panic!(
            "the completing attempt uploaded no best: {checkpoints:?}\n{}",
            logs(&[&r.log, &log2])
        )
    });
    assert_eq!(
        newest.iteration,
        Some(best_iteration),
        "{checkpoints:?}\n{}",
        logs(&[&r.log, &log2])
    );
}

/// Every (iteration, value) of every series, as exact bits.
fn rows(reply: &MetricsReply) -> BTreeSet<(String, i64, u64)> {
    reply
        .series
        .iter()
        .flat_map(|(k, s)| {
            s.iterations
                .iter()
                .zip(&s.values)
                .map(move |(&i, v)| (k.clone(), i, v.to_bits()))
        })
        .collect()
}

#[test]
fn a_server_killed_mid_stage_restarts_and_the_chain_completes_with_every_metric() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (server, url) = start_server(&data);
    let addr = url.trim_start_matches("http://").to_string();
    let token = worker_token(&data);
    let spec_file = tmp.path().join("long.toml");
    let iterations = 80;
    std::fs::write(&spec_file, long_tiny(iterations)).unwrap();
    let (_w1, log1) = start_worker(&url, &token, "w1", tmp.path());
    let id = submit(&spec_file, &url, ADMIN);

    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let rt = runtime();
    let s1 = rt.block_on(client.chain(&id)).unwrap().stages[0].id.clone();
    wait_until(
        "S1 reported loss",
        Duration::from_secs(120),
        &[&log1],
        || {
            let m = rt.block_on(client.stage_metrics(&s1, &["loss"], 100_000));
            m.is_ok_and(|m| m.series.get("loss").is_some_and(|s| s.total >= 10))
        },
    );
    let before = rt
        .block_on(client.stage_metrics(&s1, &[], 100_000))
        .unwrap();
    let mut server = server;
    server.0.kill().expect("SIGKILL");
    server.0.wait().unwrap();
    drop(server);
    // The worker goes on training and retries its reports while the server is down.
    std::thread::sleep(Duration::from_secs(2));
    let (_server, url2) = start_server_on(&addr, &data, ADMIN, &["--lease-seconds", "6"]);
    assert_eq!(url2, url);

    wait_for_chain(&url, ADMIN, &id, 3, Duration::from_secs(180), &[&log1]);
    // N.B. a new client: the old one's pooled connection died with the server.
    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let detail = rt.block_on(client.chain(&id)).unwrap();
    assert_eq!(
        detail.stages[0].attempt, 1,
        "the worker kept its lease through the restart: {:?}",
        detail.stages[0]
    );
    let after = rt
        .block_on(client.stage_metrics(&s1, &[], 100_000))
        .unwrap();
    // Nor stored twice: a batch resent after the restart is taken once.
    assert_eq!(after.series["loss"].total, iterations, "{}", logs(&[&log1]));
    let (before, after) = (rows(&before), rows(&after));
    let lost: Vec<_> = before.difference(&after).collect();
    assert!(lost.is_empty(), "rows lost in the restart: {lost:?}");
    // Nor was anything dropped while the server was down: a loss at every iteration.
    let loss: BTreeSet<i64> = after
        .iter()
        .filter(|(k, _, _)| k == "loss")
        .map(|(_, i, _)| *i)
        .collect();
    assert_eq!(
        loss,
        (1..=iterations as i64).collect(),
        "{}",
        logs(&[&log1])
    );
    let log = strip_ansi(&std::fs::read_to_string(&log1).unwrap());
    assert!(
        log.contains("metrics not sent yet") || log.contains("heartbeat failed"),
        "the worker did not see the outage:\n{log}"
    );
}

/// Starts a server, one worker and the long chain; returns once the worker has uploaded a
/// resume checkpoint of S1 (so it is mid-stage).
struct Running {
    tmp: tempfile::TempDir,
    _server: Proc,
    token: String,
    url: String,
    worker: Proc,
    log: PathBuf,
    id: String,
    s1: String,
    client: icod_worker::Client,
    rt: tokio::runtime::Runtime,
}

fn start_long_chain(s1_iterations: usize) -> Running {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (server, url) = start_server(&data);
    let token = worker_token(&data);
    let spec_file = tmp.path().join("long.toml");
    std::fs::write(&spec_file, long_tiny(s1_iterations)).unwrap();
    let (worker, log) = start_worker(&url, &token, "w1", tmp.path());
    let id = submit(&spec_file, &url, ADMIN);
    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let rt = runtime();
    let s1 = rt.block_on(client.chain(&id)).unwrap().stages[0].id.clone();
    wait_until(
        "a resume checkpoint",
        Duration::from_secs(120),
        &[&log],
        || {
            let cps = rt.block_on(client.stage_checkpoints(&s1)).unwrap();
            cps.iter().any(|c| c.kind == CheckpointKind::Resume)
        },
    );
    Running {
        tmp,
        _server: server,
        token,
        url,
        worker,
        log,
        id,
        s1,
        client,
        rt,
    }
}

#[test]
fn cancel_stops_the_running_worker_within_a_heartbeat() {
    let r = start_long_chain(400);
    let out = ok(
        run(&["cancel", &r.id, "--server", &r.url, "--token", ADMIN]),
        "icod cancel",
    );
    assert!(out.contains("canceled"), "{out}");
    // Lease 6 s → a heartbeat every 2 s; one more iteration to notice.
    wait_for_log(
        &r.log,
        "stage stopped: the lease has ended",
        Duration::from_secs(4),
    );
    let rows = stage_table(&r.url, ADMIN, &r.id);
    assert!(rows.iter().all(|(_, s)| s == "canceled"), "{rows:?}");
}

#[test]
fn sigterm_uploads_a_resume_checkpoint_and_exits() {
    let mut r = start_long_chain(400);
    let before =
        r.rt.block_on(r.client.stage_checkpoints(&r.s1))
            .unwrap()
            .iter()
            .filter(|c| c.kind == CheckpointKind::Resume)
            .count();
    let pid = r.worker.0.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let mut status = None;
    wait_until(
        "the worker exits",
        Duration::from_secs(15),
        &[&r.log],
        || {
            status = r.worker.0.try_wait().unwrap();
            status.is_some()
        },
    );
    let status = status.unwrap();
    assert!(status.success(), "{status}\n{}", logs(&[&r.log]));
    let log = strip_ansi(&std::fs::read_to_string(&r.log).unwrap());
    assert!(log.contains("shutting down"), "{log}");
    let signaled = log.find("stopping: finishing the current upload").unwrap();
    let uploaded = log.rfind("resume checkpoint uploaded").unwrap();
    assert!(
        signaled < uploaded,
        "nothing uploaded after the signal:\n{log}"
    );
    // The stop wrote one more resume checkpoint, uploaded before the exit.
    let after = r.rt.block_on(r.client.stage_checkpoints(&r.s1)).unwrap();
    let resumes = after
        .iter()
        .filter(|c| c.kind == CheckpointKind::Resume)
        .count();
    assert!(resumes > before, "{before} → {resumes}\n{log}");
    assert!(after
        .iter()
        .all(|c| c.kind == CheckpointKind::Resume || c.kind == CheckpointKind::Best));
}

/// A sweep as a lab runs one: a folder of specs submitted with a tag (one of them twice, with
/// another seed), run by a worker, then `icod compare --tag`: each configuration's row holds
/// the mean and sample sd of its chains' student scores as `icod report` shows them, an
/// untagged chain stays out, and the output comes as Markdown, JSON and CSV.
#[test]
fn icod_compare_builds_the_weighting_table_of_a_tagged_sweep_from_the_stored_reports() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server(&data);
    let worker_token = worker_token(&data);
    let (_w1, log1) = start_worker(&url, &worker_token, "w1", tmp.path());
    let sweep = tmp.path().join("sweep");
    std::fs::create_dir(&sweep).unwrap();
    let equal = TINY.replace("[s3]", "[kd]\nweighting = \"equal\"\n\n[s3]");
    let reseeded = equal.replace(
        "teacher_forcing_only = 1",
        "teacher_forcing_only = 1\nseed = 7",
    );
    assert_ne!(equal, reseeded);
    for (file, text) in [
        ("a-mkrw.toml", TINY.to_string()),
        ("b-equal.toml", equal.clone()),
        ("c-equal.toml", reseeded),
    ] {
        std::fs::write(
            sweep.join(file),
            text.replace(
                "name = \"tiny\"",
                &format!("name = \"{}\"", &file[..file.len() - 5]),
            ),
        )
        .unwrap();
    }
    std::fs::write(sweep.join("notes.txt"), "not a spec").unwrap();
    let out = ok(
        run(&[
            "submit",
            sweep.to_str().unwrap(),
            "--tag",
            "sweep",
            "--server",
            &url,
            "--token",
            ADMIN,
        ]),
        "icod submit DIR",
    );
    let ids: Vec<String> = out.lines().map(str::to_string).collect();
    assert_eq!(ids.len(), 3, "one chain per spec: {out}");
    let untagged = tmp.path().join("untagged.toml");
    std::fs::write(&untagged, &equal).unwrap();
    let other = submit(&untagged, &url, ADMIN);
    for id in ids.iter().chain([&other]) {
        wait_for_chain(&url, ADMIN, id, 3, Duration::from_secs(300), &[&log1]);
    }
    // The student's stored scores, as `icod report` reads them.
    let unseen_sr = |id: &str| -> f64 {
        let json = ok(
            run(&[
                "report", id, "--format", "json", "--server", &url, "--token", ADMIN,
            ]),
            "icod report",
        );
        let report: serde_json::Value = serde_json::from_str(&json).unwrap();
        let s = report["models"]
            .as_array()
            .unwrap()
            .iter()
            .find(|m| m["model"] == "S")
            .unwrap();
        s["val_unseen"]["sr"].as_f64().unwrap()
    };
    let compare = |format: &str| {
        ok(
            run(&[
                "compare", "--tag", "sweep", "--format", format, "--server", &url, "--token", ADMIN,
            ]),
            "icod compare",
        )
    };
    let tables: serde_json::Value = serde_json::from_str(&compare("json")).unwrap();
    let weighting = tables
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["table"] == "weighting")
        .expect("a weighting table");
    let rows = weighting["rows"].as_array().unwrap();
    let labels: Vec<&str> = rows.iter().map(|r| r["label"].as_str().unwrap()).collect();
    assert_eq!(labels, ["equal", "mkrw"]);
    let (a, b) = (unseen_sr(&ids[1]), unseen_sr(&ids[2]));
    let stat = &rows[0]["metrics"]["val_unseen"]["sr"];
    assert_eq!(
        rows[0]["chains"].as_array().unwrap().len(),
        2,
        "two seeds of one configuration, not the untagged chain"
    );
    assert_eq!(rows[0]["runs"], 2, "two seeds are two runs");
    assert!(
        (stat["mean"].as_f64().unwrap() - (a + b) / 2.0).abs() < 1e-9,
        "{stat}"
    );
    let sd = ((a - b).powi(2) / 2.0).sqrt();
    assert!(
        (stat["sd"].as_f64().unwrap_or(0.0) - sd).abs() < 1e-9,
        "{stat} vs {sd}"
    );
    let mkrw = &rows[1]["metrics"]["val_unseen"]["sr"];
    assert!((mkrw["mean"].as_f64().unwrap() - unseen_sr(&ids[0])).abs() < 1e-9);
    assert!(mkrw["sd"].is_null(), "one chain has no sd");
    // The default configuration is Table 4's row #1 too.
    assert!(tables
        .as_array()
        .unwrap()
        .iter()
        .any(|t| t["table"] == "table4"));
    let md = compare("md");
    assert!(
        md.contains("## Weighting of the meta-knowledge losses") && md.contains("| equal | 2 |"),
        "{md}"
    );
    let csv = compare("csv");
    let line = format!("weighting,mkrw,1,val_unseen,sr,{},", unseen_sr(&ids[0]));
    assert!(
        csv.starts_with("table,row,runs,split,metric,mean,sd\n") && csv.contains(&line),
        "{csv}"
    );
    // Nothing to compare is an error that says so.
    let none = run(&[
        "compare", "--tag", "nothing", "--server", &url, "--token", ADMIN,
    ]);
    assert_eq!(none.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&none.stderr).contains("no chain to compare"));
}

/// Placement (issue 19): S1 needs a label the first worker lacks. It stays queued while
/// `icod chain` says why; a worker started with `--label` takes it, and the chain completes
/// with every stage on a worker that meets its requirements.
#[test]
fn a_stage_needing_a_label_waits_until_a_worker_with_it_joins() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server(&data);
    let token = worker_token(&data);
    let spec_file = tmp.path().join("placed.toml");
    std::fs::write(
        &spec_file,
        format!("{TINY}\n[placement]\nmodels.L = {{ label = \"big\" }}\n"),
    )
    .unwrap();
    let (_plain, plain_log) = start_worker(&url, &token, "plain", tmp.path());
    wait_for_log(&plain_log, "worker registered", Duration::from_secs(30));
    let id = submit(&spec_file, &url, ADMIN);
    std::thread::sleep(Duration::from_secs(2));
    let out = ok(
        run(&["chain", &id, "--server", &url, "--token", ADMIN]),
        "icod chain",
    );
    assert!(
        out.contains("waiting for a worker with label big: no registered worker matches (plain lacks label big)"),
        "{out}"
    );
    assert!(out.contains("s1:L needs a worker with label big"), "{out}");
    assert!(
        out.contains("s2:L>S needs a worker with label big"),
        "{out}"
    );
    assert!(!logs(&[&plain_log]).contains("stage leased"));

    // A label a worker cannot claim is refused before it starts.
    let bad = run(&[
        "worker", "--server", &url, "--token", &token, "--label", "cores=64",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--label") && err.contains("cores"), "{err}");

    let (_big, big_log) = start_worker_with(&url, &token, "big", tmp.path(), &["--label", "big"]);
    wait_for_chain(
        &url,
        ADMIN,
        &id,
        3,
        Duration::from_secs(180),
        &[&plain_log, &big_log],
    );
    let ran = strip_ansi(&logs(&[&big_log]));
    for stage in ["s1:L", "s2:L>S", "s3:L<>S"] {
        assert!(
            ran.contains(&format!("stage={stage}")),
            "{stage} ran elsewhere:\n{ran}"
        );
    }
    assert!(!logs(&[&plain_log]).contains("stage leased"));
}
