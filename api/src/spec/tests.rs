use super::*;

const DEMO: &str = r#"
name = "demo"
chain = ["L", "B", "M", "S"]

[dataset.synthetic]
seed = 1

[models.L]
preset = "tiny-l"
[models.B]
preset = "tiny-b"
[models.M]
preset = "tiny-m"
[models.S]
preset = "tiny-s"

[s1]
iterations = 10
"#;

fn with(edit: &str) -> Result<ChainSpec, SpecError> {
    ChainSpec::from_toml(&format!("{DEMO}\n{edit}"))
}

#[test]
fn four_models_expand_to_the_seven_stages_of_design_md() {
    let spec = ChainSpec::from_toml(DEMO).unwrap();
    let ids: Vec<String> = spec.stages().into_iter().map(|s| s.id).collect();
    assert_eq!(
        ids,
        ["s1:L", "s2:L>B", "s3:L<>B", "s4:B>M", "s3:B<>M", "s4:M>S", "s3:M<>S"]
    );
    let stages = spec.stages();
    assert_eq!(
        stages[3].depends_on,
        ["s3:L<>B"],
        "S4 takes the refined student of S3"
    );
    assert_eq!(stages[3].teacher, "B");
    assert_eq!(plan(&["X".to_string()]).len(), 1);
    assert!(plan(&[]).is_empty());
}

#[test]
fn defaults_fill_what_the_spec_leaves_out() {
    let spec = ChainSpec::from_toml(DEMO).unwrap();
    assert_eq!(spec.s1.iterations, 10);
    assert_eq!(spec.s1.teacher_forcing_weight, 0.2);
    assert_eq!(spec.s1.max_grad_norm, 40.0);
    let cfg = spec.model_config("B", Some(136), Some(64)).unwrap();
    assert_eq!((cfg.vocab_size, cfg.feat_dim, cfg.hidden), (136, 64, 48));
}

#[test]
fn s4_defaults_to_s2_and_kd_to_the_papers_values() {
    let spec = ChainSpec::from_toml(&format!("{DEMO}\n[s2]\niterations = 7\n")).unwrap();
    assert_eq!(spec.settings(StageKind::S4).iterations, 7);
    assert_eq!(spec.settings(StageKind::S3).iterations, 300);
    let spec = ChainSpec::from_toml(&format!(
        "{DEMO}\n[s2]\niterations = 7\n[s4]\niterations = 9\n"
    ))
    .unwrap();
    assert_eq!(spec.settings(StageKind::S4).iterations, 9);
    let kd = &spec.kd;
    assert_eq!(
        (kd.alpha, kd.tau, kd.mkrw_k, kd.mkrw_temperature, kd.beta),
        (0.5, 2.0, 5.0, 4.0, 0.7)
    );
}

#[test]
fn every_config_in_the_repository_is_a_valid_spec() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut files = vec![];
    for dir in [root.clone(), root.join("ablations")] {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                files.push(path);
            }
        }
    }
    assert!(files.len() >= 22, "{files:?}");
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        if let Err(e) = ChainSpec::from_toml(&text) {
            panic!("{}: {e}", f.display());
        }
    }
}

fn repository_config(path: &str) -> ChainSpec {
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(path);
    let text = std::fs::read_to_string(&file).unwrap_or_else(|e| panic!("{path}: {e}"));
    ChainSpec::from_toml(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// MAGIC's Table 4 (tab:MAKD_ablation), copied from the paper: row #i transfers the knowledge of
/// the ticked abilities, in the paper's column order T, V, L, G, B.
const PAPER_TABLE4: [(&str, [bool; 5]); 11] = [
    ("all", [true, true, true, true, true]),
    ("without-text", [false, true, true, true, true]),
    ("without-visual", [true, false, true, true, true]),
    ("without-local", [true, true, false, true, true]),
    ("without-global", [true, true, true, false, true]),
    ("without-decision", [true, true, true, true, false]),
    ("only-text", [true, false, false, false, false]),
    ("only-visual", [false, true, false, false, false]),
    ("local-and-global", [false, false, true, true, false]),
    ("only-decision", [false, false, false, false, true]),
    ("none", [false, false, false, false, false]),
];

#[test]
fn the_table4_files_are_the_papers_eleven_rows() {
    for (i, (label, row)) in PAPER_TABLE4.iter().enumerate() {
        let path = format!("ablations/table4-{:02}-{label}.toml", i + 1);
        let spec = repository_config(&path);
        let switched = crate::kd::Ability::ALL.map(|a| spec.kd.abilities.get(a));
        assert_eq!(&switched, row, "{path} is not the paper's row #{}", i + 1);
        assert_eq!(spec.kd.kinds, crate::kd::KindSwitches::default(), "{path}");
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ablations");
    let table4_files = std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| {
            let name = e.as_ref().unwrap().file_name();
            name.to_string_lossy().starts_with("table4-")
        })
        .count();
    assert_eq!(table4_files, 11, "only the paper's rows are named table4-*");
}

#[test]
fn every_ablation_is_the_demo_outside_its_name_chain_and_kd() {
    let demo = repository_config("demo.toml");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ablations");
    for entry in std::fs::read_dir(dir).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        let mut spec = repository_config(&format!("ablations/{name}"));
        assert_eq!(spec.name, name.trim_end_matches(".toml"));
        assert_eq!(
            spec.chain,
            ["L", "B"],
            "{name}: an ablation stops at S2's student"
        );
        spec.name = demo.name.clone();
        spec.chain = demo.chain.clone();
        spec.kd = demo.kd.clone();
        assert_eq!(
            spec, demo,
            "{name} differs from configs/demo.toml outside [kd]: run scripts/ablations.py"
        );
    }
}

#[test]
fn models_of_one_chain_with_two_text_lengths_are_refused_naming_the_field() {
    let spec = DEMO.replace(
        "[models.M]\npreset = \"tiny-m\"",
        "[models.M]\npreset = \"tiny-m\"\nmax_text_len = 64",
    );
    let e = ChainSpec::from_toml(&spec).unwrap_err();
    assert_eq!(e.field, "models.M.max_text_len", "{e}");
    assert!(
        e.message.contains("is 64 but models.L.max_text_len is 128"),
        "{e}"
    );
    let all = DEMO.replace("preset = \"tiny-", "max_text_len = 64\npreset = \"tiny-");
    let spec = ChainSpec::from_toml(&all).unwrap();
    assert!(spec
        .chain
        .iter()
        .all(|m| spec.models[m].max_text_len == Some(64)));
}

#[test]
fn stages_select_by_sr_plus_spl_unless_told_sr_plus_sdtw() {
    let spec = ChainSpec::from_toml(DEMO).unwrap();
    assert_eq!(spec.s1.select_by, SelectionMetric::SrSpl);
    let json = serde_json::to_string(&spec.s1).unwrap();
    assert!(
        !json.contains("select_by"),
        "the default leaves stored settings as they were"
    );
    let rxr = ChainSpec::from_toml(&DEMO.replace(
        "iterations = 10",
        "iterations = 10\nselect_by = \"sr+sdtw\"",
    ))
    .unwrap();
    assert_eq!(rxr.s1.select_by, SelectionMetric::SrSdtw);
    assert_eq!(rxr.s2.select_by, SelectionMetric::SrSpl, "set per stage");
    let back: StageSettings =
        serde_json::from_str(&serde_json::to_string(&rxr.s1).unwrap()).unwrap();
    assert_eq!(back, rxr.s1);
    let e = ChainSpec::from_toml(
        &DEMO.replace("iterations = 10", "iterations = 10\nselect_by = \"spl\""),
    )
    .unwrap_err();
    assert!(
        e.message.contains("sr+spl") && e.message.contains("sr+sdtw"),
        "{e}"
    );
}

#[test]
fn the_stage_cache_is_on_unless_the_spec_turns_it_off() {
    assert!(ChainSpec::from_toml(DEMO).unwrap().cache);
    let off =
        ChainSpec::from_toml(&DEMO.replace("name = \"demo\"", "name = \"demo\"\ncache = false"))
            .unwrap();
    assert!(!off.cache);
    let text = DEMO.replace("name = \"demo\"", "name = \"demo\"\ncache = \"yes\"");
    assert!(ChainSpec::from_toml(&text).is_err(), "a flag, not a string");
}

#[test]
fn toml_json_round_trip() {
    let spec = ChainSpec::from_toml(DEMO).unwrap();
    let json = serde_json::to_string(&spec).unwrap();
    let back: ChainSpec = serde_json::from_str(&json).unwrap();
    assert_eq!(back, spec);
}

#[test]
fn errors_name_the_field() {
    let cases: &[(&str, &str, &str)] = &[
        (
            "[models.X]\npreset = \"huge\"",
            "models.X.preset",
            "unknown preset",
        ),
        ("[kd]\nbeta = -1.0", "kd.beta", "not >= 0"),
        ("[s3]\nlr = 2.0", "s3.lr", "must be in"),
        (
            "[models.Y]\npreset = \"tiny-l\"\nhidden = 62",
            "models.Y.heads",
            "not divisible",
        ),
        (
            "[models.Z]\npreset = \"tiny-l\"\ntext_layers = 0",
            "models.Z.text_layers",
            "",
        ),
    ];
    for (edit, field, words) in cases {
        let e = with(edit).unwrap_err();
        assert_eq!(&e.field, field, "{edit}: {e}");
        assert!(e.message.contains(words), "{edit}: {e}");
    }
    let e = ChainSpec::from_toml(&DEMO.replace(
        "iterations = 10",
        "iterations = 10\ngrounding_iterations = 10",
    ))
    .unwrap_err();
    assert_eq!(e.field, "s1.grounding_iterations");
    assert!(e.message.contains("less than iterations (10)"), "{e}");
    let e = ChainSpec::from_toml(&DEMO.replace(
        "iterations = 10",
        "iterations = 10\ngrounding_iterations = 2\ngrounding_batch_size = 1",
    ))
    .unwrap_err();
    assert_eq!(e.field, "s1.grounding_batch_size");
    let e = with("[s3]\ngrounding_iterations = 5").unwrap_err();
    assert_eq!(e.field, "s3.grounding_iterations");
    assert!(e.message.contains("from scratch"), "{e}");
    assert!(with("[s2]\ngrounding_iterations = 5").is_ok());
    let ok = ChainSpec::from_toml(&DEMO.replace(
        "iterations = 10",
        "iterations = 10\ngrounding_iterations = 9\ngrounding_batch_size = 2",
    ))
    .unwrap();
    assert_eq!(ok.s1.grounding_iterations, 9);
    for (path, words) in [
        ("../../../../etc", "no '..' component"),
        ("r2r/../..", "no '..' component"),
        ("/etc", "not absolute"),
        ("", "must not be empty"),
    ] {
        let e = ChainSpec::from_toml(&DEMO.replace(
            "[dataset.synthetic]\nseed = 1",
            &format!("[dataset.r2r]\npath = {path:?}"),
        ))
        .unwrap_err();
        assert_eq!(e.field, "dataset.r2r.path", "{path:?}: {e}");
        assert!(e.message.contains(words), "{path:?}: {e}");
    }
    let e = ChainSpec::from_toml(&DEMO.replace("seed = 1", "seed = 1\nnoise = -0.5")).unwrap_err();
    assert_eq!(e.field, "dataset.synthetic.noise");
    let e = ChainSpec::from_toml(&DEMO.replace("iterations = 10", "lr = -0.1")).unwrap_err();
    assert_eq!(e.field, "s1.lr");
    let e = ChainSpec::from_toml(&DEMO.replace("\"M\", \"S\"]", "\"M\", \"Q\"]")).unwrap_err();
    assert_eq!(e.field, "chain[3]");
    assert!(e.message.contains("\"Q\""), "{e}");
    let e = ChainSpec::from_toml(&DEMO.replace("[\"L\", \"B\", \"M\", \"S\"]", "[]")).unwrap_err();
    assert_eq!(e.field, "chain");
    let e = ChainSpec::from_toml(&DEMO.replace("iterations = 10", "iterations = 10\nbogus = 1"))
        .unwrap_err();
    assert!(e.field.starts_with("line "), "{e}");
    assert!(e.message.contains("bogus"), "{e}");
    let bad = DEMO.replace("iterations = 10", "iterations = \"ten\"");
    let line = 1 + bad.lines().position(|l| l.contains("\"ten\"")).unwrap();
    let e = ChainSpec::from_toml(&bad).unwrap_err();
    assert_eq!(e.field, format!("line {line}"), "{e}");
}

/// DEMO with its first model's table and S1's replaced.
fn with_l_and_s1(l_extra: &str, s1: &str) -> Result<ChainSpec, SpecError> {
    let text = DEMO
        .replace(
            "preset = \"tiny-l\"",
            &format!("preset = \"tiny-l\"\n{l_extra}"),
        )
        .replace("[s1]\niterations = 10", &format!("[s1]\n{s1}"));
    ChainSpec::from_toml(&text)
}

#[test]
fn s1_may_train_nothing_only_when_the_first_model_has_weights_to_start_from() {
    let e = with_l_and_s1("", "iterations = 0").unwrap_err();
    assert_eq!(e.field, "s1.iterations");
    assert!(e.message.contains("models.L.init"), "{e}");
    let spec = with_l_and_s1("init = \"l.safetensors\"", "iterations = 0").unwrap();
    assert_eq!(spec.models["L"].init.as_deref(), Some("l.safetensors"));
    assert_eq!(spec.s1.iterations, 0);
    let e = with_l_and_s1(
        "init = \"l.safetensors\"",
        "iterations = 0\ngrounding_iterations = 5",
    )
    .unwrap_err();
    assert_eq!(e.field, "s1.grounding_iterations");
    // Every other stage still needs an iteration.
    let e = with("[s2]\niterations = 0").unwrap_err();
    assert_eq!(e.field, "s2.iterations");
}

#[test]
fn init_must_name_something_and_init_strict_needs_it() {
    let e = with_l_and_s1("init = \" \"", "iterations = 1").unwrap_err();
    assert_eq!(e.field, "models.L.init");
    let e = with_l_and_s1("init_strict = false", "iterations = 1").unwrap_err();
    assert_eq!(e.field, "models.L.init_strict");
    let long = "x".repeat(2000);
    let e = with_l_and_s1(&format!("init = \"{long}\""), "iterations = 1").unwrap_err();
    assert_eq!(e.field, "models.L.init");
}

#[test]
fn a_spec_without_init_serialises_as_before() {
    // Stored specs and stage configs (and so cache keys) of chains without `init` keep their
    // bytes: the new fields are left out when unset.
    let spec = ChainSpec::from_toml(DEMO).unwrap();
    let json = serde_json::to_string(&spec).unwrap();
    assert!(
        !json.contains("\"init\"") && !json.contains("init_strict"),
        "{json}"
    );
}

#[test]
fn init_names_come_with_init_and_read_longest_prefix_first() {
    let e = with_l_and_s1("init_names = { \"a.\" = \"b.\" }", "iterations = 1").unwrap_err();
    assert_eq!(e.field, "models.L.init_names");
    let e = with_l_and_s1(
        "init = \"x\"\ninit_names = { \"\" = \"b.\" }",
        "iterations = 1",
    )
    .unwrap_err();
    assert_eq!(e.field, "models.L.init_names");
    let spec = with_l_and_s1(
        "init = \"x\"\ninit_names = { \"bert.\" = \"lang_encoder.\", \"bert.embeddings.\" = \"embeddings.\" }",
        "iterations = 1",
    )
    .unwrap();
    assert_eq!(
        spec.models["L"].init_renames(),
        [
            ("bert.embeddings.".to_string(), "embeddings.".to_string()),
            ("bert.".to_string(), "lang_encoder.".to_string()),
        ]
    );
}
