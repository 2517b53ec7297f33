//! Agent tests on tiny configurations: shapes, gradient flow to every variable, masking,
//! checkpoint round trips, seeded reproducibility and the analytic parameter count.

use candle::{DType, Device, Tensor, Var, D};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::kd::grad_abs_sum;

const B: usize = 2;
const V: usize = PANO_VIEWS;
const N: usize = 5;
const L: usize = 7;
const VOCAB: usize = 40;
const FEAT: usize = 12;

fn tiny(name: &str) -> AgentConfig {
    AgentConfig::preset(name)
        .unwrap()
        .with_vocab(VOCAB)
        .with_feat_dim(FEAT)
}

/// One batch of observations, drawn from a seeded RNG (not candle's).
struct Batch {
    tokens: Tensor,
    text_mask: Tensor,
    pano: PanoInput,
    view_to_node: Tensor,
    node_mask: Tensor,
    node_visited: Tensor,
    node_steps: Tensor,
    node_dist: Tensor,
}

fn batch(dev: &Device) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(1234);
    let mut uniform = |n: usize| {
        (0..n)
            .map(|_| rng.gen_range(-1.0f32..1.0))
            .collect::<Vec<_>>()
    };
    let feats = Tensor::from_vec(uniform(B * V * FEAT), (B, V, FEAT), dev).unwrap();
    let mut angles = Vec::new();
    for _ in 0..B {
        for v in 0..V {
            let heading = (v % 12) as f32 * std::f32::consts::PI / 6.0;
            let elevation = ((v / 12) as f32 - 1.0) * std::f32::consts::PI / 6.0;
            angles.extend([
                heading.sin(),
                heading.cos(),
                elevation.sin(),
                elevation.cos(),
            ]);
        }
    }
    let angles = Tensor::from_vec(angles, (B, V, 4), dev).unwrap();
    // The second panorama has its last 6 views padded.
    let mut view_mask = vec![1u8; B * V];
    for m in &mut view_mask[B * V - 6..] {
        *m = 0;
    }
    let tokens: Vec<u32> = (0..B * L)
        .map(|i| (4 + (i * 7) % (VOCAB - 4)) as u32)
        .collect();
    // The second instruction is 5 tokens long.
    let text_mask: Vec<u8> = (0..B * L).map(|i| u8::from(i < L || i % L < 5)).collect();
    // Example 0: node 0 current (visited), node 1 via views 3 and 4, node 2 via view 10, node 3
    // a far frontier node, node 4 visited earlier and seen through view 30.
    // Example 1: node 0 current, node 1 via view 7, node 2 far frontier, nodes 3–4 padding.
    let mut v2n = vec![-1i64; B * V];
    v2n[3] = 1;
    v2n[4] = 1;
    v2n[10] = 2;
    v2n[30] = 4;
    v2n[V + 7] = 1;
    Batch {
        tokens: Tensor::from_vec(tokens, (B, L), dev).unwrap(),
        text_mask: Tensor::from_vec(text_mask, (B, L), dev).unwrap(),
        pano: PanoInput {
            feats,
            angles,
            mask: Tensor::from_vec(view_mask, (B, V), dev).unwrap(),
        },
        view_to_node: Tensor::from_vec(v2n, (B, V), dev).unwrap(),
        node_mask: Tensor::new(&[[1u8, 1, 1, 1, 1], [1, 1, 1, 0, 0]], dev).unwrap(),
        node_visited: Tensor::new(&[[1u8, 0, 0, 0, 1], [1, 0, 0, 0, 0]], dev).unwrap(),
        node_steps: Tensor::new(&[[2u32, 2, 2, 1, 1], [0, 0, 40, 0, 0]], dev).unwrap(),
        node_dist: Tensor::new(
            &[[0f32, 1.5, 2.0, 4.5, 3.0], [0.0, 2.2, 5.1, 0.0, 0.0]],
            dev,
        )
        .unwrap(),
    }
}

/// Node embeddings as a rollout builds them from this step's encoding: visited current node ←
/// pooled panorama, neighbours ← mean of the views that see them, older nodes ← other views.
fn graph(pano: &PanoEncoding, b: &Batch, mem: Tensor) -> GraphInput {
    let view = |i: usize, v: usize| pano.embeds.get(i).unwrap().get(v).unwrap();
    let mean = |i: usize, vs: &[usize]| {
        let t: Vec<Tensor> = vs.iter().map(|&v| view(i, v)).collect();
        Tensor::stack(&t, 0).unwrap().mean(0).unwrap()
    };
    let pooled = |i: usize| pano.pooled.get(i).unwrap();
    let zeros = pooled(0).zeros_like().unwrap();
    let ex0 = [
        pooled(0),
        mean(0, &[3, 4]),
        view(0, 10),
        mean(0, &[20, 21]),
        view(0, 30),
    ];
    let ex1 = [
        pooled(1),
        view(1, 7),
        mean(1, &[15, 16, 17]),
        zeros.clone(),
        zeros,
    ];
    let node_embeds = Tensor::stack(
        &[
            Tensor::stack(&ex0, 0).unwrap(),
            Tensor::stack(&ex1, 0).unwrap(),
        ],
        0,
    )
    .unwrap();
    GraphInput {
        view_to_node: b.view_to_node.clone(),
        node_embeds,
        node_mask: b.node_mask.clone(),
        node_visited: b.node_visited.clone(),
        node_steps: b.node_steps.clone(),
        node_dist: b.node_dist.clone(),
        mem,
    }
}

fn run(agent: &Agent, b: &Batch, train: bool, rng: &mut ChaCha8Rng) -> StepOutput {
    let dev = b.tokens.device();
    let text = agent
        .encode_text(&b.tokens, &b.text_mask, train, rng)
        .unwrap();
    let pano = agent.encode_panorama(&b.pano, train, rng).unwrap();
    let g = graph(&pano, b, agent.initial_mem(B, dev).unwrap());
    agent.step(&text, &pano, &g, train, rng).unwrap()
}

fn vec2(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_dtype(DType::F32).unwrap().to_vec2::<f32>().unwrap()
}

fn sorted_vars(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap();
    let mut vars: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn output_shapes() {
    let dev = Device::Cpu;
    let cfg = tiny("tiny-b");
    let (agent, _) = Agent::build(&cfg, 0, &dev).unwrap();
    let b = batch(&dev);
    let out = run(&agent, &b, false, &mut ChaCha8Rng::seed_from_u64(0));
    let (h, heads) = (cfg.hidden, cfg.heads);
    assert_eq!(out.logits.dims(), [B, N + 1]);
    assert_eq!(out.mask.dims(), [B, N + 1]);
    assert_eq!(out.mask.dtype(), DType::U8);
    assert_eq!(out.new_mem.dims(), [B, h]);
    let k = &out.knowledge;
    assert_eq!(k.text.hidden.dims(), [B, L, h]);
    assert_eq!(k.text.attn.dims(), [B, heads, L, L]);
    assert_eq!(k.visual.hidden.dims(), [B, V, h]);
    assert_eq!(k.visual.attn.dims(), [B, heads, V, V]);
    assert_eq!(k.local.hidden.dims(), [B, 2 + V, h]);
    assert_eq!(k.local.attn.dims(), [B, heads, 2 + V, 2 + V]);
    assert_eq!(
        k.local.cross_attn.as_ref().unwrap().probs.dims(),
        [B, heads, 2 + V, L]
    );
    assert_eq!(k.local.mask.dims(), [B, 2 + V]);
    assert_eq!(k.global.hidden.dims(), [B, 2 + N, h]);
    assert_eq!(k.global.attn.dims(), [B, heads, 2 + N, 2 + N]);
    assert_eq!(
        k.global.cross_attn.as_ref().unwrap().probs.dims(),
        [B, heads, 2 + N, L]
    );
    assert_eq!(k.decision.logits.dims(), [B, N + 1]);
    assert_eq!(k.decision.fuse_weight.dims(), [B, 1]);
    assert!(k.text.cross_attn.is_none() && k.visual.cross_attn.is_none());
    // Attention rows are distributions.
    let rows = k.global.attn.sum(D::Minus1).unwrap().flatten_all().unwrap();
    assert!(flat(&rows).iter().all(|s| (s - 1.0).abs() < 1e-4));
    assert!(k.tensors().iter().all(|t| flat(&t.flatten_all().unwrap())
        .iter()
        .all(|v| v.is_finite())));
    // Abilities are named as MAKD configs name them.
    for a in Ability::ALL {
        assert_eq!(Ability::from_name(a.name()), Some(a));
        assert_eq!(k.encoder(a).is_none(), a == Ability::Decision);
    }
}

#[test]
fn candidate_mask_and_zero_probabilities() {
    let dev = Device::Cpu;
    let (agent, _) = Agent::build(&tiny("tiny-m"), 3, &dev).unwrap();
    let b = batch(&dev);
    let out = run(&agent, &b, false, &mut ChaCha8Rng::seed_from_u64(0));
    // Stop always; visited (0, 4) and padded (ex. 1: 3, 4) nodes never.
    let want = vec![vec![1u8, 0, 1, 1, 1, 0], vec![1, 0, 1, 1, 0, 0]];
    assert_eq!(out.mask.to_vec2::<u8>().unwrap(), want);
    let probs = vec2(&candle_nn::ops::softmax(&out.logits, D::Minus1).unwrap());
    let logits = vec2(&out.logits);
    for i in 0..B {
        for j in 0..=N {
            if want[i][j] == 0 {
                assert_eq!(probs[i][j], 0.0, "example {i} candidate {j}");
                assert_eq!(logits[i][j], MASKED_LOGIT);
            } else {
                assert!(probs[i][j] > 0.0, "example {i} candidate {j}");
            }
        }
        assert!((probs[i].iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
    // Log-probabilities stay finite, so 0·log p terms of a KL are 0, not NaN.
    let logp = vec2(&candle_nn::ops::log_softmax(&out.logits, D::Minus1).unwrap());
    assert!(logp.iter().flatten().all(|v| v.is_finite()));
}

#[test]
fn every_variable_gets_a_gradient() {
    let dev = Device::Cpu;
    for (name, activation) in [("tiny-l", Activation::Gelu), ("tiny-s", Activation::Relu)] {
        let cfg = AgentConfig {
            activation,
            cross_layers: 2,
            ..tiny(name)
        };
        let (agent, varmap) = Agent::build(&cfg, 7, &dev).unwrap();
        let b = batch(&dev);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // Two steps, so [MEM] carries the first step's state into the second.
        let text = agent
            .encode_text(&b.tokens, &b.text_mask, true, &mut rng)
            .unwrap();
        let pano = agent.encode_panorama(&b.pano, true, &mut rng).unwrap();
        let first = agent
            .step(
                &text,
                &pano,
                &graph(&pano, &b, agent.initial_mem(B, &dev).unwrap()),
                true,
                &mut rng,
            )
            .unwrap();
        let out = agent
            .step(
                &text,
                &pano,
                &graph(&pano, &b, first.new_mem),
                true,
                &mut rng,
            )
            .unwrap();
        // Cross-entropy on the fused logits: example 0 goes to node 1, example 1 stops.
        let logp = candle_nn::ops::log_softmax(&out.logits, D::Minus1).unwrap();
        let target = Tensor::new(&[2u32, 0], &dev).unwrap().unsqueeze(1).unwrap();
        let ce = logp
            .gather(&target, 1)
            .unwrap()
            .mean_all()
            .unwrap()
            .neg()
            .unwrap();
        // A small knowledge loss, as MAKD adds.
        let mut kd = out.new_mem.sqr().unwrap().mean_all().unwrap();
        for t in out.knowledge.tensors() {
            kd = (kd + t.sqr().unwrap().mean_all().unwrap()).unwrap();
        }
        let loss = (ce + (kd * 1e-3).unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        let mut missing = Vec::new();
        for (var_name, var) in sorted_vars(&varmap) {
            match grad_abs_sum(&grads, var.as_tensor()).unwrap() {
                None => missing.push(format!("{var_name} (no gradient)")),
                Some(norm) => {
                    if !(norm > 0.0 && norm.is_finite()) {
                        missing.push(format!("{var_name} (|grad| = {norm})"));
                    }
                }
            }
        }
        assert!(
            missing.is_empty(),
            "{name}: variables without gradient: {missing:#?}"
        );
    }
}

#[test]
fn logits_alone_reach_every_variable() {
    // The decision loss by itself trains the whole agent; the knowledge losses only add to it.
    let dev = Device::Cpu;
    let (agent, varmap) = Agent::build(&tiny("tiny-m"), 11, &dev).unwrap();
    let b = batch(&dev);
    let out = run(&agent, &b, false, &mut ChaCha8Rng::seed_from_u64(0));
    let logp = candle_nn::ops::log_softmax(&out.logits, D::Minus1).unwrap();
    let target = Tensor::new(&[3u32, 2], &dev).unwrap().unsqueeze(1).unwrap();
    let loss = logp
        .gather(&target, 1)
        .unwrap()
        .mean_all()
        .unwrap()
        .neg()
        .unwrap();
    let grads = loss.backward().unwrap();
    let silent: Vec<String> = sorted_vars(&varmap)
        .into_iter()
        .filter(|(_, v)| {
            grad_abs_sum(&grads, v.as_tensor())
                .unwrap()
                .is_none_or(|g| g == 0.0)
        })
        .map(|(k, _)| k)
        .collect();
    assert!(
        silent.is_empty(),
        "variables the logits do not reach: {silent:#?}"
    );
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let dev = Device::Cpu;
    let cfg = tiny("tiny-s");
    let (agent, varmap) = Agent::build(&cfg, 21, &dev).unwrap();
    let b = batch(&dev);
    let before = run(&agent, &b, false, &mut ChaCha8Rng::seed_from_u64(0));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("agent.safetensors");
    varmap.save(&path).unwrap();

    // Into a fresh VarMap (the training path: resume and keep training).
    let mut fresh = VarMap::new();
    let loaded = Agent::new(VarBuilder::from_varmap(&fresh, DType::F32, &dev), &cfg).unwrap();
    fresh.load(&path).unwrap();
    let after = run(&loaded, &b, false, &mut ChaCha8Rng::seed_from_u64(0));
    assert_eq!(vec2(&before.logits), vec2(&after.logits));
    assert_eq!(vec2(&before.new_mem), vec2(&after.new_mem));

    // Straight from the file (the evaluation path).
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&path], DType::F32, &dev).unwrap() };
    let mmapped = Agent::new(vb, &cfg).unwrap();
    let again = run(&mmapped, &b, false, &mut ChaCha8Rng::seed_from_u64(0));
    assert_eq!(vec2(&before.logits), vec2(&again.logits));
}

#[test]
fn seeds_decide_weights_and_outputs() {
    let dev = Device::Cpu;
    let cfg = tiny("tiny-m");
    let b = batch(&dev);
    let weights = |seed| {
        let (_, varmap) = Agent::build(&cfg, seed, &dev).unwrap();
        sorted_vars(&varmap)
            .into_iter()
            .map(|(k, v)| (k, flat(v.as_tensor())))
            .collect::<Vec<_>>()
    };
    assert_eq!(weights(5), weights(5));
    assert_ne!(weights(5), weights(6));

    let outputs = |seed, train, dropout_seed| {
        let (agent, _) = Agent::build(&cfg, seed, &dev).unwrap();
        vec2(
            &run(
                &agent,
                &b,
                train,
                &mut ChaCha8Rng::seed_from_u64(dropout_seed),
            )
            .logits,
        )
    };
    assert_eq!(outputs(5, false, 0), outputs(5, false, 0));
    assert_eq!(
        outputs(5, false, 0),
        outputs(5, false, 1),
        "eval ignores the RNG"
    );
    assert_ne!(outputs(5, false, 0), outputs(6, false, 0));
    // Dropout masks come from the caller's RNG: same seed, same masks.
    assert_eq!(outputs(5, true, 9), outputs(5, true, 9));
    assert_ne!(outputs(5, true, 9), outputs(5, true, 10));
    assert_ne!(outputs(5, true, 9), outputs(5, false, 9));
}

#[test]
fn initialisation_follows_bert() {
    let cfg = tiny("tiny-l");
    let (_, varmap) = Agent::build(&cfg, 1, &Device::Cpu).unwrap();
    for (name, var) in sorted_vars(&varmap) {
        let v = flat(var.as_tensor());
        match init_kind(&name, &cfg) {
            InitKind::Ones => assert!(v.iter().all(|&x| x == 1.0), "{name}"),
            InitKind::Zeros => assert!(v.iter().all(|&x| x == 0.0), "{name}"),
            InitKind::Normal(std) => {
                assert!(v.iter().any(|&x| x != 0.0), "{name}");
                assert!(v.iter().all(|&x| (x as f64).abs() < 8.0 * std), "{name}");
            }
        }
    }
    let data = varmap.data().lock().unwrap();
    assert_eq!(
        init_kind("text.embeddings.LayerNorm.weight", &cfg),
        InitKind::Ones
    );
    assert!(data.contains_key("text.encoder.layer.0.attention.self.query.weight"));
    assert!(!data.contains_key("text.encoder.layer.0.attention.self.key.bias"));
}

#[test]
fn analytic_parameter_count_matches_built_models() {
    let dev = Device::Cpu;
    let mut configs: Vec<AgentConfig> = ["tiny-l", "tiny-b", "tiny-m", "tiny-s"].map(tiny).to_vec();
    configs.push(AgentConfig::preset("paper-s").unwrap());
    configs.push(AgentConfig {
        intermediate: 50,
        angle_dim: 6,
        max_steps: 7,
        text_layers: 3,
        ..tiny("tiny-b")
    });
    for cfg in configs {
        let (_, varmap) = Agent::build(&cfg, 0, &dev).unwrap();
        let by_module = cfg.param_breakdown();
        assert_eq!(param_count(&varmap), cfg.param_count(), "{cfg:?}");
        let want = [
            by_module.text,
            by_module.visual,
            by_module.local,
            by_module.global,
            by_module.decision,
        ];
        for (prefix, want) in MODULE_PREFIXES.iter().zip(want) {
            assert_eq!(
                param_count_under(&varmap, prefix),
                want,
                "{prefix} of {cfg:?}"
            );
        }
    }
}

#[test]
fn padded_instructions_stay_finite() {
    // `--no-instructions`: every token is padding.
    let dev = Device::Cpu;
    let (agent, _) = Agent::build(&tiny("tiny-s"), 2, &dev).unwrap();
    let mut b = batch(&dev);
    b.text_mask = Tensor::zeros((B, L), DType::U8, &dev).unwrap();
    b.tokens = Tensor::zeros((B, L), DType::U32, &dev).unwrap();
    let out = run(&agent, &b, false, &mut ChaCha8Rng::seed_from_u64(0));
    assert!(vec2(&out.logits).iter().flatten().all(|v| v.is_finite()));
    assert!(out
        .knowledge
        .tensors()
        .iter()
        .all(|t| flat(t).iter().all(|v| v.is_finite())));
}

#[test]
fn wrong_inputs_are_reported() {
    let dev = Device::Cpu;
    let cfg = tiny("tiny-s");
    let (agent, _) = Agent::build(&cfg, 2, &dev).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let b = batch(&dev);
    let bad_tokens = Tensor::new(&[[VOCAB as u32]], &dev).unwrap();
    let ones = Tensor::ones((1, 1), DType::U8, &dev).unwrap();
    let err = agent
        .encode_text(&bad_tokens, &ones, false, &mut rng)
        .unwrap_err();
    assert!(err.to_string().contains("vocab_size"), "{err}");
    let long = Tensor::zeros((1, cfg.max_text_len + 1), DType::U32, &dev).unwrap();
    let err = agent
        .encode_text(&long, &long.ones_like().unwrap(), false, &mut rng)
        .unwrap_err();
    assert!(err.to_string().contains("max_text_len"), "{err}");
    let pano = PanoInput {
        feats: Tensor::zeros((B, V, FEAT + 1), DType::F32, &dev).unwrap(),
        ..b.pano.clone()
    };
    let err = agent.encode_panorama(&pano, false, &mut rng).unwrap_err();
    assert!(err.to_string().contains("feat_dim"), "{err}");
    let bad_cfg = AgentConfig { heads: 3, ..cfg };
    let vm = VarMap::new();
    let err = Agent::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &bad_cfg).unwrap_err();
    assert!(err.to_string().contains("heads"), "{err}");
}

#[test]
fn several_views_of_one_node_combine_by_logsumexp() {
    let dev = Device::Cpu;
    let logits = Tensor::new(&[[1.0f32, 2.0, 5.0, -1.0]], &dev).unwrap();
    let v2n = Tensor::new(&[[0i64, 0, -1, 1]], &dev).unwrap();
    let nav = Tensor::new(&[[1u8, 1, 0, 1]], &dev).unwrap();
    let mapped = vec2(&super::agent::local_on_nodes_for_tests(
        &logits, &v2n, &nav, 3,
    ));
    let lse = (1f32.exp() + 2f32.exp()).ln();
    assert!((mapped[0][0] - lse).abs() < 1e-5, "{mapped:?}");
    assert!((mapped[0][1] + 1.0).abs() < 1e-6);
    assert_eq!(mapped[0][2], 0.0, "a node no view reaches gets a neutral 0");
}

#[test]
fn grounding_match_scores_are_a_soft_max_over_words_averaged_over_heads() {
    let dev = Device::Cpu;
    // [heads 2, S 1, B 2, L 3]; instruction 1's third word is masked out.
    let masked = MASK_BIAS_FOR_TESTS;
    let scores = Tensor::new(
        &[
            [[[0.0f32, 1.0, 2.0], [3.0, 0.0, masked]]],
            [[[1.0f32, 1.0, 1.0], [-1.0, 1.0, masked]]],
        ],
        &dev,
    )
    .unwrap();
    let got = vec2(&super::agent::match_scores_for_tests(&scores));
    let lse = |xs: &[f32]| xs.iter().map(|x| x.exp()).sum::<f32>().ln();
    let want0 = (lse(&[0.0, 1.0, 2.0]) + lse(&[1.0, 1.0, 1.0])) / 2.0;
    let want1 = (lse(&[3.0, 0.0]) + lse(&[-1.0, 1.0])) / 2.0;
    assert!((got[0][0] - want0).abs() < 1e-5, "{got:?} vs {want0}");
    assert!((got[0][1] - want1).abs() < 1e-5, "{got:?} vs {want1}");
}

const MASK_BIAS_FOR_TESTS: f32 = -1e9;

/// GOAT's environment dropout on the raw view features: drawn only in training, from the
/// seeded RNG (same seed, same encoding), and at 0 it draws nothing at all.
#[test]
fn feature_dropout_is_seeded_trains_only_and_draws_nothing_at_zero() {
    let dev = Device::Cpu;
    let b = batch(&dev);
    let encode = |feat_dropout: f32, train: bool, seed: u64| {
        let cfg = AgentConfig {
            feat_dropout,
            dropout: 0.0,
            ..tiny("tiny-s")
        };
        let (agent, _) = Agent::build(&cfg, 0, &dev).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pano = agent.encode_panorama(&b.pano, train, &mut rng).unwrap();
        (
            pano.embeds.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            rng.get_word_pos(),
        )
    };
    let (eval, _) = encode(0.5, false, 1);
    let (train, drawn) = encode(0.5, true, 1);
    assert_ne!(train, eval, "dropped features change the encoding");
    assert_eq!(encode(0.5, true, 1).0, train, "same seed, same masks");
    assert_ne!(encode(0.5, true, 2).0, train);
    let (off, none_drawn) = encode(0.0, true, 1);
    assert_eq!(off, encode(0.0, false, 1).0);
    assert_eq!(none_drawn, 0, "p = 0 draws nothing");
    assert!(drawn > 0);
    assert_eq!(AgentConfig::preset("paper-l").unwrap().feat_dropout, 0.5);
}
