//! Bring your own teacher (issue 18) through the real server and worker: a chain whose first
//! model starts from an earlier chain's S1 checkpoint, by id or as a file `icod submit`
//! uploads, trains nothing in S1 and hands S2 the same teacher.

mod common;

use std::path::Path;
use std::time::Duration;

use common::*;
use icod_api::checkpoint::CheckpointKind;
use icod_api::views::MetricsReply;

const ADMIN: &str = "init-weights-test-admin";

/// TINY with its chain and S1 iterations replaced and `extra` added to `[models.L]`.
fn spec(chain: &str, s1_iterations: usize, l_extra: &str) -> String {
    let text = TINY
        .replace(r#"chain = ["L", "S"]"#, &format!("chain = {chain}"))
        .replace(
            "[models.L]\npreset = \"tiny-s\"",
            &format!("[models.L]\npreset = \"tiny-s\"\n{l_extra}"),
        )
        .replace(
            "[s1]\niterations = 3",
            &format!("[s1]\niterations = {s1_iterations}"),
        );
    assert!(text.contains(&format!("iterations = {s1_iterations}")));
    text
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// `(iteration, value)` pairs of a stored series.
fn series(reply: &MetricsReply, key: &str) -> Vec<(i64, f64)> {
    let s = reply
        .series
        .get(key)
        .unwrap_or_else(|| panic!("no {key}: {:?}", reply.series.keys()));
    s.iterations
        .iter()
        .copied()
        .zip(s.values.iter().copied())
        .collect()
}

#[test]
fn a_chain_from_an_earlier_chains_teacher_skips_s1_and_distils_from_the_same_teacher() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("server");
    let (_server, url) = start_server_on("127.0.0.1:0", &data, ADMIN, &["--lease-seconds", "6"]);
    let (_worker, log) = start_worker(&url, &worker_token(&data), "w1", tmp.path());
    let client = icod_worker::Client::new(&url, ADMIN).unwrap();
    let rt = runtime();
    let metrics = |stage_id: &str| {
        rt.block_on(client.stage_metrics(stage_id, &[], 100_000))
            .unwrap()
    };
    let stage_id = |chain: &str, name: &str| {
        let detail = rt.block_on(client.chain(chain)).unwrap();
        detail
            .stages
            .iter()
            .find(|s| s.name == name)
            .unwrap_or_else(|| panic!("no stage {name}"))
            .id
            .clone()
    };

    // An earlier chain trains L (S1 alone).
    let earlier = submit(
        &write(tmp.path(), "earlier.toml", &spec(r#"["L"]"#, 3, "")),
        &url,
        ADMIN,
    );
    wait_for_chain(&url, ADMIN, &earlier, 1, Duration::from_secs(120), &[&log]);
    let earlier_s1 = stage_id(&earlier, "s1:L");
    let trained = metrics(&earlier_s1);
    // TINY's S1 validates once, at its last iteration: that is its best.
    let [(3, sr)] = series(&trained, "val_unseen/sr")[..] else {
        panic!("{:?}", series(&trained, "val_unseen/sr"))
    };
    let [(3, spl)] = series(&trained, "val_unseen/spl")[..] else {
        panic!("one validation")
    };
    let best = rt
        .block_on(client.stage_checkpoints(&earlier_s1))
        .unwrap()
        .into_iter()
        .find(|c| c.kind == CheckpointKind::Best && c.iteration == Some(3))
        .expect("S1 kept its best checkpoint");

    // A new chain starts L from that checkpoint, by its id, and trains nothing in S1.
    let from_id = submit(
        &write(
            tmp.path(),
            "from-id.toml",
            &spec(r#"["L", "S"]"#, 0, &format!("init = \"{}\"", best.id)),
        ),
        &url,
        ADMIN,
    );
    wait_for_chain(&url, ADMIN, &from_id, 3, Duration::from_secs(180), &[&log]);
    let s1 = metrics(&stage_id(&from_id, "s1:L"));
    assert_eq!(series(&s1, "val_unseen/sr"), [(0, sr)], "L as it was given");
    assert_eq!(series(&s1, "val_unseen/spl"), [(0, spl)]);
    assert!(
        !s1.series.contains_key("loss"),
        "S1 trained nothing: {:?}",
        s1.series.keys()
    );
    assert_eq!(series(&s1, "init/variables_missing"), [(0, 0.0)]);
    assert!(series(&s1, "init/variables_set")[0].1 > 0.0);
    // The report's row of L is that validation.
    let report = ok(
        run(&[
            "report", &from_id, "--format", "json", "--server", &url, "--token", ADMIN,
        ]),
        "icod report",
    );
    let report: serde_json::Value = serde_json::from_str(&report).unwrap();
    let l_row = report["models"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["model"] == "L")
        .unwrap_or_else(|| panic!("{report}"));
    assert_eq!(l_row["val_unseen"]["sr"].as_f64(), Some(sr), "{l_row}");
    // S2's student starts from the same teacher SR the earlier run reached.
    let s2 = metrics(&stage_id(&from_id, "s2:L>S"));
    assert_eq!(series(&s2, "L/val_unseen/sr"), [(0, sr)]);
    // The lineage names the earlier chain's checkpoint as consumed by the new S1.
    let detail: serde_json::Value = rt.block_on(async {
        reqwest::Client::new()
            .get(format!("{url}/api/v1/checkpoints/{}", best.id))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    });
    let new_s1 = stage_id(&from_id, "s1:L");
    assert!(
        detail["consumers"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c["stage_id"] == new_s1.as_str()),
        "{detail}"
    );

    // The same teacher as a local file (here exported under DUET's names): `icod submit`
    // uploads it and submits its id.
    let file = tmp.path().join("teacher.safetensors");
    fetch(&url, ADMIN, &earlier, "L", &file);
    // `icod export` writes it under DUET's names, which read back as the same model.
    let exported = tmp.path().join("teacher-duet.safetensors");
    let out = run(&[
        "export",
        file.to_str().unwrap(),
        "--to",
        "pytorch",
        "-o",
        exported.to_str().unwrap(),
    ]);
    let said = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{said}");
    assert!(said.contains("under VLN-DUET's names"), "{said}");
    let (names, _) = icod_distill::train::checkpoint::read_tensors(&exported).unwrap();
    assert!(names.contains_key("lang_encoder.layer.0.attention.self.query.weight"));
    assert!(
        !names.keys().any(|k| k.starts_with("text.")),
        "{:?}",
        names.keys()
    );
    let not_a_model = run(&[
        "export",
        exported.to_str().unwrap(),
        "--to",
        "pytorch",
        "-o",
        "x",
    ]);
    assert_eq!(not_a_model.status.code(), Some(2));
    let local = write(
        tmp.path(),
        "from-file.toml",
        &spec(
            r#"["L"]"#,
            0,
            &format!("init = {:?}", file.to_str().unwrap()),
        ),
    );
    let out = run(&[
        "submit",
        local.to_str().unwrap(),
        "--server",
        &url,
        "--token",
        ADMIN,
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let from_file = ok(out, "icod submit").trim().to_string();
    assert!(stderr.contains("models.L.init: uploaded"), "{stderr}");
    wait_for_chain(
        &url,
        ADMIN,
        &from_file,
        1,
        Duration::from_secs(120),
        &[&log],
    );
    let s1 = metrics(&stage_id(&from_file, "s1:L"));
    assert_eq!(series(&s1, "val_unseen/sr"), [(0, sr)]);

    // What cannot start a model is refused before anything is submitted, naming the field.
    let refused = |l_extra: &str, s1_iterations: usize| {
        let path = write(
            tmp.path(),
            "refused.toml",
            &spec(r#"["L"]"#, s1_iterations, l_extra),
        );
        let out = run(&[
            "submit",
            path.to_str().unwrap(),
            "--server",
            &url,
            "--token",
            ADMIN,
        ]);
        assert_eq!(out.status.code(), Some(2), "{l_extra}");
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let e = refused("init = \"00000000-0000-7000-8000-000000000000\"", 0);
    assert!(
        e.contains("models.L.init") && e.contains("no checkpoint or uploaded weights"),
        "{e}"
    );
    let e = refused("init = \"no-such-file.safetensors\"", 0);
    assert!(
        e.contains("models.L.init") && e.contains("neither a file"),
        "{e}"
    );
    let e = refused("", 0);
    assert!(e.contains("s1.iterations"), "{e}");
    let chains = rt.block_on(client.chains(50)).unwrap();
    assert_eq!(chains.len(), 3, "nothing refused was stored");
}
