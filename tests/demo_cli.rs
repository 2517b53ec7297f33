//! `icod demo` end to end: the real binary starts its own server and two workers, runs a tiny
//! chain to its report, and a second run on the same data dir finds the chain finished.

mod common;

use std::path::Path;
use std::process::Output;
use std::time::Instant;

use common::{icod, start_server_on, TINY};

fn demo(spec: &Path, data: &Path) -> Output {
    icod()
        .args(["demo", "--workers", "2", "--spec"])
        .arg(spec)
        .arg("--data-dir")
        .arg(data)
        .output()
        .expect("icod demo runs")
}

/// The model names of the report's models table (rows after its header).
fn model_rows(md: &str) -> Vec<String> {
    md.lines()
        .skip_while(|l| !l.starts_with("| model |"))
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .filter_map(|l| l.split('|').nth(1).map(|c| c.trim().to_string()))
        .collect()
}

#[test]
fn demo_runs_a_tiny_chain_to_its_report_and_a_rerun_reports_without_training() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tmp.path().join("tiny.toml");
    std::fs::write(&spec, TINY).unwrap();
    let data = tmp.path().join("demo");

    let started = Instant::now();
    let first = demo(&spec, &data);
    let out = String::from_utf8_lossy(&first.stdout);
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "{}\n{out}\n{err}", first.status);
    // What the demo says is on stdout (`icod demo >log` keeps it): without a terminal, each
    // stage's status changes and validations as lines, then the chain's end and the report.
    assert!(out.contains("submitted chain"), "{out}");
    let said = |stage: &str, what: &str| {
        out.lines()
            .any(|l| l.split_whitespace().next() == Some(stage) && l.contains(what))
    };
    assert!(said("s1:L", "succeeded"), "{out}");
    assert!(said("s1:L", "validation at it 3"), "{out}");
    assert!(said("s2:L>S", "succeeded"), "{out}");
    assert!(
        out.lines()
            .any(|l| l.starts_with("chain ") && l.ends_with(" succeeded")),
        "{out}"
    );
    assert_eq!(model_rows(&out), ["L", "S"], "{out}");
    assert!(out.contains("## Co-training (S3)"), "{out}");
    assert!(
        out.contains("| unseen NE | unseen OSR | unseen nDTW | unseen sDTW |"),
        "the S3 table carries R2R's path metrics: {out}"
    );
    eprintln!("first demo run: {:?}", started.elapsed());

    let worker_log = data.join("logs/demo-w1.log");
    let log_len = std::fs::metadata(&worker_log).unwrap().len();
    let second = demo(&spec, &data);
    let out2 = String::from_utf8_lossy(&second.stdout);
    let err2 = String::from_utf8_lossy(&second.stderr);
    assert!(second.status.success(), "{}\n{out2}\n{err2}", second.status);
    assert!(out2.contains("already finished"), "{out2}");
    assert!(!out2.contains("submitted chain"), "{out2}");
    assert!(!out2.contains("started 2 workers"), "{out2}");
    assert_eq!(model_rows(&out2), ["L", "S"], "{out2}");
    // No worker ran: its log was not even recreated.
    assert_eq!(std::fs::metadata(&worker_log).unwrap().len(), log_len);
    // The same numbers as the first time (the FPS column is measured anew: skip it).
    let metrics = |md: &str| -> Vec<String> {
        md.lines()
            .filter(|l| l.starts_with("| L |") || l.starts_with("| S |"))
            .map(|l| {
                let cols: Vec<&str> = l.split('|').collect();
                [&cols[..7], &cols[8..]].concat().join("|")
            })
            .collect()
    };
    assert_eq!(metrics(&out), metrics(&out2));

    // The demo's server, started again by hand: `icod watch`, `icod report` and
    // `icod submit --watch` against it.
    let id = out
        .lines()
        .find_map(|l| l.strip_prefix("submitted chain "))
        .and_then(|l| l.split_whitespace().next())
        .unwrap()
        .to_string();
    let admin = std::fs::read_to_string(data.join("admin-token")).unwrap();
    let (_server, url) = start_server_on("127.0.0.1:0", &data.join("server"), admin.trim(), &[]);
    let with = |args: &[&str]| {
        icod()
            .args(args)
            .args(["--server", &url, "--token", admin.trim()])
            .output()
            .unwrap()
    };
    let listed = with(&["workers"]);
    assert!(listed.status.success(), "{listed:?}");
    let listed = String::from_utf8_lossy(&listed.stdout);
    assert!(
        listed.contains("demo-w1") && listed.contains("demo-w2"),
        "{listed}"
    );
    assert_eq!(
        listed.lines().count(),
        3,
        "a header and the two workers: {listed}"
    );

    let watched = with(&["watch", &id]);
    assert_eq!(watched.status.code(), Some(0), "{watched:?}");
    assert!(String::from_utf8_lossy(&watched.stderr).contains("succeeded"));

    let report = with(&["report", &id, "--format", "json"]);
    assert!(report.status.success(), "{report:?}");
    let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    let models = report["models"].as_array().unwrap();
    assert_eq!(models.len(), 2, "{report}");
    // S's numbers are the stored validation with the best SR + SPL of the stage it came from.
    let s = &models[1];
    assert_eq!(s["model"], "S");
    let client = icod_worker::Client::new(&url, admin.trim()).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let chain = rt.block_on(client.chain(&id)).unwrap();
    let stage = chain
        .stages
        .iter()
        .find(|st| st.name == s["stage"].as_str().unwrap())
        .unwrap();
    let stored = rt
        .block_on(client.stage_metrics(&stage.id, &["S/val_unseen/sr", "S/val_unseen/spl"], 1000))
        .unwrap();
    let sr = &stored.series["S/val_unseen/sr"].values;
    let spl = &stored.series["S/val_unseen/spl"].values;
    let best = (0..sr.len())
        .map(|i| sr[i] + spl[i])
        .fold(f64::MIN, f64::max);
    let got = s["val_unseen"]["sr"].as_f64().unwrap() + s["val_unseen"]["spl"].as_f64().unwrap();
    assert_eq!(got, best, "{report}\n{stored:?}");
    assert!(sr.contains(&s["val_unseen"]["sr"].as_f64().unwrap()));

    // The same spec again: every stage is served from the cache, so it succeeds without a
    // worker, and `--watch` exits 0 once it has.
    let again = with(&["submit", spec.to_str().unwrap(), "--watch"]);
    assert_eq!(again.status.code(), Some(0), "{again:?}");

    // Uncached and no worker: it waits; canceled, `icod watch` ends with exit code 1.
    let uncached = tmp.path().join("uncached.toml");
    std::fs::write(
        &uncached,
        TINY.replace("name = \"tiny\"", "name = \"tiny\"\ncache = false"),
    )
    .unwrap();
    let submitted = with(&["submit", uncached.to_str().unwrap()]);
    assert!(submitted.status.success(), "{submitted:?}");
    let id2 = String::from_utf8_lossy(&submitted.stdout)
        .trim()
        .to_string();
    let canceled = with(&["cancel", &id2]);
    assert!(canceled.status.success(), "{canceled:?}");
    let watched = with(&["watch", &id2]);
    assert_eq!(watched.status.code(), Some(1), "{watched:?}");
    assert!(String::from_utf8_lossy(&watched.stderr).contains("canceled"));
    // A refusal from the server: its message, exit code 2.
    let missing = with(&["watch", "00000000-0000-7000-8000-000000000000"]);
    assert_eq!(missing.status.code(), Some(2), "{missing:?}");
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no chain with id"));
}

#[test]
fn bench_orchestrator_measures_grants_and_ingestion() {
    let out = icod()
        .args(["bench", "orchestrator", "--workers", "2", "--stages", "5"])
        .args(["--warmup", "3", "--batches", "2", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["stages"], 5);
    assert_eq!(r["warmup"], 3);
    assert_eq!(r["ingest_points"], 2 * 2 * 500);
    let p50 = r["grant_p50_ms"].as_f64().unwrap();
    let p99 = r["grant_p99_ms"].as_f64().unwrap();
    assert!(p50 > 0.0 && p50 <= p99, "{r}");
    let submit = r["submit_p50_ms"].as_f64().unwrap();
    assert!(
        submit > 0.0 && submit <= r["submit_p99_ms"].as_f64().unwrap(),
        "{r}"
    );
    assert!(r["ingest_points_per_second"].as_f64().unwrap() > 0.0, "{r}");
}

/// `icod bench train` runs every phase of every stage on its own: S1 here has grounding,
/// teacher forcing alone and sampling; S2 teacher forcing and sampling; S3 sampling.
#[test]
fn bench_train_times_every_phase_of_every_stage_with_its_peak_memory() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tmp.path().join("tiny.toml");
    let text = TINY.replace(
        "[s1]\niterations = 3\n",
        "[s1]\niterations = 3\ngrounding_iterations = 1\ngrounding_batch_size = 4\n\
         teacher_forcing_only = 2\n",
    );
    assert_ne!(text, TINY, "the replaced lines are in TINY");
    std::fs::write(&spec, text).unwrap();
    let out = icod()
        .env("XDG_CACHE_HOME", tmp.path().join("cache"))
        .args(["bench", "train"])
        .arg(&spec)
        .args(["--iterations", "2", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    let phases: Vec<(&str, &str)> = rows
        .iter()
        .map(|r| (r["stage"].as_str().unwrap(), r["phase"].as_str().unwrap()))
        .collect();
    assert_eq!(
        phases,
        [
            ("s1:L", "grounding"),
            ("s1:L", "teacher_forcing"),
            ("s1:L", "sampling"),
            ("s2:L>S", "teacher_forcing"),
            ("s2:L>S", "sampling"),
            ("s3:L<>S", "sampling"),
        ]
    );
    for r in &rows {
        assert_eq!(r["iterations"], 2, "{r}");
        assert_eq!(r["batch"], 4, "{r}");
        let rate = r["iterations_per_s"].as_f64().unwrap();
        assert!(rate > 0.0 && rate.is_finite(), "{r}");
        assert!(r["peak_rss_mib"].as_f64().unwrap() > 0.0, "{r}");
    }
}

/// `icod bench step` and `icod bench infer` on two shards: the batch split in two, each half on
/// its own thread with one thread for its tensor operations; a split the batch or the threads
/// cannot take is refused naming the flag.
#[test]
fn benches_split_the_batch_into_shards_and_refuse_impossible_splits() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tmp.path().join("tiny.toml");
    std::fs::write(&spec, TINY).unwrap();
    let spec = spec.to_str().unwrap();
    let step: &[&str] = &["step", "--preset", "tiny-s", "--decisions", "2"];
    let infer: &[&str] = &["infer", spec];
    for bench in [step, infer] {
        let run = |args: &[&str]| {
            icod()
                .arg("bench")
                .args(bench)
                .args(["--batch", "3", "--seconds", "0"])
                .args(args)
                .output()
                .unwrap()
        };
        let out = run(&["--threads", "2", "--shards", "2", "--json"]);
        assert!(out.status.success(), "{bench:?}: {out:?}");
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        // `bench infer` gives a row per model of the chain, `bench step` one object.
        let rows = r.as_array().cloned().unwrap_or_else(|| vec![r.clone()]);
        assert!(!rows.is_empty(), "{bench:?}: {r}");
        for r in &rows {
            assert_eq!(
                (r["shards"].clone(), r["threads"].clone()),
                (2.into(), 2.into()),
                "{bench:?}: {r}"
            );
        }
        if bench == step {
            assert!(r["iterations"].as_u64().unwrap() >= 3, "{r}");
            assert!(r["sgemm_gflops_per_s"].as_f64().unwrap() > 0.0, "{r}");
        } else {
            for r in &rows {
                assert!(r["steps"].as_u64().unwrap() >= 5, "{r}");
                let fps = r["fps"].as_f64().unwrap();
                assert!(fps > 0.0, "{r}");
                let (gflops, achieved) = (
                    r["gflops_per_step"].as_f64().unwrap(),
                    r["achieved_gflops_per_s"].as_f64().unwrap(),
                );
                assert!(gflops > 0.0, "{r}");
                assert!((achieved - gflops * fps).abs() <= 1e-9 * achieved, "{r}");
                let share = achieved / r["sgemm_gflops_per_s"].as_f64().unwrap();
                assert!(
                    (r["share_of_sgemm"].as_f64().unwrap() - share).abs() < 1e-12,
                    "{r}"
                );
            }
        }
        for (args, says) in [
            (
                ["--threads", "3", "--shards", "2"],
                "--threads (3) must be a multiple of --shards (2)",
            ),
            (
                ["--threads", "2", "--shards", "4"],
                "--shards: 4 is more than the batch (3)",
            ),
            (
                ["--threads", "2", "--shards", "0"],
                "--threads and --shards must be at least 1",
            ),
        ] {
            let out = run(&args);
            assert_eq!(out.status.code(), Some(2), "{bench:?} {args:?}: {out:?}");
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert!(stderr.contains(says), "{bench:?} {args:?}: {stderr}");
        }
    }
}

/// Where `icod demo` puts its data without `--data-dir`, found cheaply: a file where its
/// `server/` directory must go stops it at once, and the error names the full path.
fn demo_dir_refused(home: &Path, cwd: &Path, xdg_data_home: &str, spec: &Path) -> String {
    let out = icod()
        .current_dir(cwd)
        .env("HOME", home)
        .env("XDG_DATA_HOME", xdg_data_home)
        .args(["demo", "--spec"])
        .arg(spec)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "demo went on: {err}");
    err
}

#[test]
fn demo_keeps_its_data_in_the_xdg_data_dir_with_empty_meaning_unset() {
    let tmp = tempfile::tempdir().unwrap();
    let (home, cwd) = (tmp.path().join("home"), tmp.path().join("cwd"));
    std::fs::create_dir_all(&cwd).unwrap();
    let spec = tmp.path().join("tiny.toml");
    std::fs::write(&spec, TINY).unwrap();
    let blocker = |dir: &Path| {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("server"), "in the way").unwrap();
        dir.join("server")
    };

    // Empty and relative values are unset: ~/.local/share/icod/demo, not ./icod/demo.
    let expected = blocker(&home.join(".local/share/icod/demo"));
    for value in ["", "relative"] {
        let err = demo_dir_refused(&home, &cwd, value, &spec);
        assert!(
            err.contains(&format!("creating {}", expected.display())),
            "XDG_DATA_HOME={value:?}: {err}"
        );
        assert!(!cwd.join("icod").exists() && !cwd.join("relative").exists());
    }

    let xdg = tmp.path().join("xdg");
    let expected = blocker(&xdg.join("icod/demo"));
    let err = demo_dir_refused(&home, &cwd, xdg.to_str().unwrap(), &spec);
    assert!(
        err.contains(&format!("creating {}", expected.display())),
        "{err}"
    );

    // A relative --data-dir is made absolute before anything is printed or created.
    blocker(&cwd.join("mine"));
    let out = icod()
        .current_dir(&cwd)
        .args(["demo", "--data-dir", "mine", "--spec"])
        .arg(&spec)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("creating {}", cwd.join("mine/server").display())),
        "{err}"
    );
}
