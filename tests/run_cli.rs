//! `icod run`, `icod eval checkpoint` and `icod profile` as a user runs them: the real binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn icod(args: &[&str], cache: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_icod-under-test"))
        .args(args)
        .env("ICOD_CACHE", cache)
        .output()
        .expect("icod runs")
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

const TINY: &str = r#"
name = "tiny"
chain = ["L", "S"]

[dataset.synthetic]
seed = 5
houses = 2
unseen_houses = 1
paths_per_house = 6

[models.L]
preset = "tiny-s"

[models.S]
preset = "tiny-s"

[s1]
iterations = 3
batch_size = 4
eval_every = 3
resume_every = 1
seed = 2

[s2]
iterations = 2
batch_size = 4
eval_every = 2
eval_episodes = 6
teacher_forcing_only = 1

[s3]
iterations = 1
batch_size = 4
lr = 1e-4
eval_episodes = 6
"#;

/// `TINY`'s dataset table, for cases that swap it.
const SYNTHETIC: &str =
    "[dataset.synthetic]\nseed = 5\nhouses = 2\nunseen_houses = 1\npaths_per_house = 6\n";

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn run_until_s1_then_eval_checkpoint_reproduces_the_reported_metrics() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tmp.path().join("tiny.toml");
    std::fs::write(&spec, TINY).unwrap();
    let out = tmp.path().join("run");
    let o = icod(
        &[
            "run",
            spec.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--until",
            "s1:L",
        ],
        tmp.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let stage: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("stages/s1-L/stage.json")).unwrap())
            .unwrap();
    assert_eq!(stage["status"], "done");
    let reported = stage["final_eval"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e[0] == "val_unseen")
        .unwrap()[1]
        .clone();
    let metrics = std::fs::read_to_string(out.join("stages/s1-L/metrics.jsonl")).unwrap();
    let losses = metrics.lines().filter(|l| l.contains("\"loss\"")).count();
    assert_eq!(losses, 3, "one loss point per iteration");

    // The last checkpoint, evaluated on the spec's dataset, gives the numbers S1 reported.
    let ckpt = out.join("stages/s1-L/L.last.safetensors");
    let traj = tmp.path().join("traj.json");
    let o = icod(
        &[
            "eval",
            "checkpoint",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--dataset",
            spec.to_str().unwrap(),
            "--split",
            "val_unseen",
            "--json",
            "--trajectories",
            traj.to_str().unwrap(),
        ],
        tmp.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let got: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in ["episodes", "sr", "spl", "ne", "ndtw"] {
        assert_eq!(got[k], reported[k], "{k}: eval {got} vs run {reported}");
    }
    // The submission file it wrote is scored the same by `icod eval trajectories`.
    let data = std::fs::read_dir(out.join("data"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let o = icod(
        &[
            "eval",
            "trajectories",
            "--connectivity",
            data.join("connectivity").to_str().unwrap(),
            "--annotations",
            data.join("R2R_val_unseen.json").to_str().unwrap(),
            "--trajectories",
            traj.to_str().unwrap(),
            "--json",
        ],
        tmp.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let again: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(again["sr"], got["sr"]);
    assert_eq!(again["spl"], got["spl"]);

    // --no-instructions runs and is scored on the same episodes.
    let o = icod(
        &[
            "eval",
            "checkpoint",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--dataset",
            spec.to_str().unwrap(),
            "--split",
            "val_unseen",
            "--json",
            "--no-instructions",
        ],
        tmp.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let blind: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(blind["episodes"], got["episodes"]);

    // Running again skips the finished stage and runs the rest of the chain: S2, then S3.
    let o = icod(
        &[
            "run",
            spec.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        tmp.path(),
    );
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("s1:L: finished earlier, skipped"), "{err}");
    let read = |p: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join(p)).unwrap()).unwrap()
    };
    let s2 = read("stages/s2-L-S/stage.json");
    let models = s2["models"].as_array().unwrap();
    assert_eq!(models.len(), 2);
    assert_eq!(models[0]["name"], "L");
    assert_eq!(models[0]["trained"], false);
    assert_eq!(models[1]["name"], "S");
    assert_eq!(models[1]["trained"], true);
    // S3 starts from S2's student and S1's teacher and hands on both.
    let s3 = read("stages/s3-L-S/stage.json");
    for m in s3["models"].as_array().unwrap() {
        let file = out.join(m["output"].as_str().unwrap());
        assert!(file.starts_with(out.join("stages/s3-L-S")), "{file:?}");
        assert!(file.is_file(), "{file:?}");
    }
    let report = read("report.json");
    let names: Vec<&str> = report["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["model"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["L", "S"]);
    for m in report["models"].as_array().unwrap() {
        assert_eq!(m["stage"], "s3:L<>S");
        assert!(m["fps"].as_f64().unwrap() > 0.0);
        assert!(m["params_m"].as_f64().unwrap() > 0.0);
    }
    // The S3 row's "after" is the S3 stage record's, "before" S3's own validation.
    let row = &report["s3"][0];
    assert_eq!(row["stage"], "s3:L<>S");
    let s3_models = s3["models"].as_array().unwrap();
    for (i, m) in row["models"].as_array().unwrap().iter().enumerate() {
        let unseen = |key: &str| {
            s3_models[i][key]
                .as_array()
                .unwrap()
                .iter()
                .find(|e| e[0] == "val_unseen")
                .unwrap()[1]
                .clone()
        };
        assert_eq!(m["before_unseen"], unseen("before"));
        assert_eq!(m["after_unseen"], unseen("after"));
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in [
        "| L | s3:L<>S |",
        "| S | s3:L<>S |",
        "| s3:L<>S | L |",
        "| s3:L<>S | S |",
    ] {
        assert!(md.contains(needle), "{needle} in\n{md}");
    }
    // A third run has nothing left to do.
    let o = icod(
        &[
            "run",
            spec.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        tmp.path(),
    );
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert_eq!(err.matches("finished earlier, skipped").count(), 3, "{err}");
}

#[test]
fn bad_specs_and_arguments_exit_2_naming_the_problem() {
    assert!(TINY.contains(SYNTHETIC), "the cases below swap this table");
    let tmp = tempfile::tempdir().unwrap();
    let cases = [
        (
            TINY.replace("\"tiny-s\"\n\n[s1]", "\"tiny-x\"\n\n[s1]"),
            "models.S.preset",
        ),
        (
            TINY.replace("chain = [\"L\", \"S\"]", "chain = [\"L\", \"Q\"]"),
            "chain[1]",
        ),
        (TINY.replace("seed = 2", "seed = 2\nlr = -1.0"), "s1.lr"),
        (TINY.replace("lr = 1e-4", "lr = 0.0"), "s3.lr"),
        (format!("{TINY}\n[kd]\nalpha = 1.5\n"), "kd.alpha"),
        (
            format!("{TINY}\n[kd]\nweighting = \"random\"\n"),
            "line 38: unknown variant `random`",
        ),
        (
            TINY.replace("seed = 2", "seed = 2\nbatchsize = 3"),
            "batchsize",
        ),
        // A dataset path may not leave the data root (`..`) or ignore it (absolute).
        (
            TINY.replace(SYNTHETIC, "[dataset.r2r]\npath = \"../../../../etc\"\n"),
            "dataset.r2r.path: must stay inside the data root: no '..' component",
        ),
        (
            TINY.replace(SYNTHETIC, "[dataset.r2r]\npath = \"/etc\"\n"),
            "dataset.r2r.path: must be relative to the data root, not absolute",
        ),
    ];
    for (i, (text, needle)) in cases.iter().enumerate() {
        let spec = tmp.path().join(format!("bad{i}.toml"));
        std::fs::write(&spec, text).unwrap();
        let out = tmp.path().join(format!("run{i}"));
        let o = icod(
            &[
                "run",
                spec.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
            tmp.path(),
        );
        assert_eq!(o.status.code(), Some(2), "case {i}");
        assert!(stderr(&o).contains(needle), "case {i}: {}", stderr(&o));
    }
    let spec = tmp.path().join("good.toml");
    std::fs::write(&spec, TINY).unwrap();
    let o = icod(
        &[
            "run",
            spec.to_str().unwrap(),
            "--out",
            tmp.path().join("r").to_str().unwrap(),
            "--until",
            "s9:Z",
        ],
        tmp.path(),
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("s1:L, s2:L>S, s3:L<>S"),
        "{}",
        stderr(&o)
    );
    let o = icod(
        &[
            "eval",
            "checkpoint",
            "--checkpoint",
            spec.to_str().unwrap(),
            "--dataset",
            spec.to_str().unwrap(),
            "--split",
            "val_unseen",
        ],
        tmp.path(),
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("not a safetensors file"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_run_directory_refuses_another_spec() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a.toml");
    let b = tmp.path().join("b.toml");
    std::fs::write(&a, TINY.replace("iterations = 3", "iterations = 1")).unwrap();
    std::fs::write(&b, TINY.replace("iterations = 3", "iterations = 2")).unwrap();
    let out = tmp.path().join("run");
    let args = |s: &Path| {
        vec![
            "run".to_string(),
            s.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--until".into(),
            "s1:L".into(),
        ]
    };
    let o = Command::new(env!("CARGO_BIN_EXE_icod-under-test"))
        .args(args(&a))
        .env("ICOD_CACHE", tmp.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let o = Command::new(env!("CARGO_BIN_EXE_icod-under-test"))
        .args(args(&b))
        .env("ICOD_CACHE", tmp.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("different spec"), "{}", stderr(&o));
}

#[test]
fn profile_of_the_paper_chain_matches_table_3() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = workspace().join("configs/paper-r2r.toml");
    let o = icod(&["profile", spec.to_str().unwrap(), "--json"], tmp.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["model"].as_str().unwrap()).collect();
    assert_eq!(names, ["L", "B", "M", "S"]);
    let l = rows[0]["params_m"].as_f64().unwrap();
    assert!((l - 190.96).abs() / 190.96 < 0.2, "L has {l} M parameters");
    for (row, paper) in rows[1..].iter().zip([0.303, 0.158, 0.058]) {
        let ratio = row["params_vs_first"].as_f64().unwrap();
        assert!(
            (ratio - paper).abs() < 0.03,
            "{}: {ratio} vs {paper}",
            row["model"]
        );
    }
    assert_eq!(rows[0]["hidden"], 768);
    assert_eq!(rows[3]["heads"], 2);
    // The demo's tiny chain profiles too (its dataset is generated on the fly).
    let o = icod(
        &[
            "profile",
            workspace().join("configs/demo.toml").to_str().unwrap(),
        ],
        tmp.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("params (M)"));
}

/// Ctrl-C during S1 stops after the current iteration with a resume checkpoint and exit code
/// 130; running again continues where it stopped, so every iteration is in the log once.
#[test]
fn ctrl_c_saves_a_resume_checkpoint_and_the_next_run_continues() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tmp.path().join("long.toml");
    let long = TINY
        .replace("iterations = 3\n", "iterations = 60\n")
        .replace("eval_every = 3\n", "eval_every = 60\neval_episodes = 4\n")
        .replace("resume_every = 1\n", "resume_every = 0\n");
    std::fs::write(&spec, &long).unwrap();
    let out = tmp.path().join("run");
    let args = [
        "run",
        spec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--until",
        "s1:L",
    ];
    let child = Command::new(env!("CARGO_BIN_EXE_icod-under-test"))
        .args(args)
        .env("ICOD_CACHE", tmp.path())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let metrics = out.join("stages/s1-L/metrics.jsonl");
    let losses = |text: &str| -> Vec<u64> {
        text.lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|p| p["key"] == "loss")
            .map(|p| p["iteration"].as_u64().unwrap())
            .collect()
    };
    let started = std::time::Instant::now();
    while losses(&std::fs::read_to_string(&metrics).unwrap_or_default()).len() < 2 {
        assert!(started.elapsed().as_secs() < 120, "no training progress");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap()
        .success());
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(130), "{err}");
    assert!(
        err.contains("Run the same command again to continue"),
        "{err}"
    );
    assert!(out.join("stages/s1-L/L.resume.safetensors").is_file());
    assert!(!out.join("stages/s1-L/stage.json").exists());
    let done_before = losses(&std::fs::read_to_string(&metrics).unwrap()).len();
    assert!(done_before < 60, "stopped early: {done_before}");

    let o = icod(&args, tmp.path());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("resuming from"), "{}", stderr(&o));
    let all = losses(&std::fs::read_to_string(&metrics).unwrap());
    assert_eq!(all, (1..=60).collect::<Vec<u64>>());
}
