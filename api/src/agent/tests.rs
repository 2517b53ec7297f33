use super::*;

/// Table 3 of the paper: parameters (M) of MAGIC-L/B/M/S.
const PAPER_L: f64 = 190.96;
const PAPER_RATIOS: [(&str, f64); 3] = [("paper-b", 0.303), ("paper-m", 0.158), ("paper-s", 0.058)];

#[test]
fn presets_are_valid_and_follow_table_3() {
    for name in PRESETS {
        let cfg = AgentConfig::preset(name).unwrap();
        cfg.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(cfg.intermediate, 4 * cfg.hidden, "{name}");
    }
    for (name, hidden) in [
        ("paper-l", 768),
        ("paper-b", 384),
        ("paper-m", 256),
        ("paper-s", 128),
    ] {
        let cfg = AgentConfig::preset(name).unwrap();
        assert_eq!(
            (
                cfg.text_layers,
                cfg.pano_layers,
                cfg.cross_layers,
                cfg.hidden,
                cfg.heads
            ),
            (6, 2, 3, hidden, hidden / 64),
            "{name}"
        );
        assert_eq!((cfg.vocab_size, cfg.feat_dim), (50265, 768));
    }
    assert!(AgentConfig::preset("paper-xl").is_none());
}

#[test]
fn paper_parameter_counts_match_table_3() {
    let l = AgentConfig::preset("paper-l").unwrap().param_count() as f64 / 1e6;
    assert!(
        (l - PAPER_L).abs() / PAPER_L <= 0.20,
        "paper-l has {l:.2} M parameters, the paper {PAPER_L} M"
    );
    for (name, paper_ratio) in PAPER_RATIOS {
        let m = AgentConfig::preset(name).unwrap().param_count() as f64 / 1e6;
        let ratio = m / l;
        assert!(
            (ratio - paper_ratio).abs() <= 0.03,
            "{name}: {m:.2} M, {ratio:.3} of L (paper {paper_ratio})"
        );
    }
}

#[test]
fn validation_names_the_field() {
    let base = AgentConfig::preset("tiny-l").unwrap();
    let cases: Vec<(&str, AgentConfig)> = vec![
        (
            "heads",
            AgentConfig {
                heads: 5,
                ..base.clone()
            },
        ),
        (
            "heads",
            AgentConfig {
                heads: 0,
                ..base.clone()
            },
        ),
        (
            "text_layers",
            AgentConfig {
                text_layers: 0,
                ..base.clone()
            },
        ),
        (
            "pano_layers",
            AgentConfig {
                pano_layers: 0,
                ..base.clone()
            },
        ),
        (
            "cross_layers",
            AgentConfig {
                cross_layers: 0,
                ..base.clone()
            },
        ),
        (
            "hidden",
            AgentConfig {
                hidden: 0,
                ..base.clone()
            },
        ),
        ("vocab_size", base.clone().with_vocab(0)),
        ("feat_dim", base.clone().with_feat_dim(0)),
        (
            "dropout",
            AgentConfig {
                dropout: 1.0,
                ..base.clone()
            },
        ),
        (
            "attn_dropout",
            AgentConfig {
                attn_dropout: -0.1,
                ..base.clone()
            },
        ),
        (
            "layer_norm_eps",
            AgentConfig {
                layer_norm_eps: 0.0,
                ..base.clone()
            },
        ),
        (
            "init_std",
            AgentConfig {
                init_std: f64::NAN,
                ..base.clone()
            },
        ),
    ];
    for (field, cfg) in cases {
        let err = cfg.validate().unwrap_err();
        assert_eq!(err.field(), field, "{err}");
        assert!(err.to_string().contains(field), "{err}");
    }
    let err = AgentConfig { heads: 5, ..base }.validate().unwrap_err();
    assert!(err.to_string().contains("not divisible"), "{err}");
}

#[test]
fn spec_resolves_presets_and_overrides() {
    let spec: AgentSpec =
        serde_json::from_str(r#"{"preset": "tiny-m", "vocab_size": 321, "feat_dim": 12}"#).unwrap();
    let cfg = spec.into_config().unwrap();
    assert_eq!(
        cfg,
        AgentConfig::preset("tiny-m")
            .unwrap()
            .with_vocab(321)
            .with_feat_dim(12)
    );

    let err = AgentSpec {
        preset: Some("huge".into()),
        ..Default::default()
    }
    .into_config()
    .unwrap_err();
    assert_eq!(err.field(), "preset");
    assert!(err.to_string().contains("tiny-s"), "{err}");

    let err = AgentSpec {
        hidden: Some(32),
        ..Default::default()
    }
    .into_config()
    .unwrap_err();
    assert_eq!(err, ConfigError::Missing("vocab_size"));

    let err = AgentSpec {
        preset: Some("tiny-l".into()),
        heads: Some(3),
        ..Default::default()
    }
    .into_config()
    .unwrap_err();
    assert_eq!(err.field(), "heads");

    let bad: Result<AgentSpec, _> = serde_json::from_str(r#"{"hiden": 3}"#);
    assert!(bad.unwrap_err().to_string().contains("hiden"));
}

#[test]
fn config_round_trips_through_json() {
    let cfg = AgentConfig::preset("paper-m").unwrap();
    let json = serde_json::to_string(&cfg).unwrap();
    assert_eq!(serde_json::from_str::<AgentConfig>(&json).unwrap(), cfg);
}
