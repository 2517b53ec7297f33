//! The instruction's cross-attention keys and values are projected once per episode and kept
//! in its `TextEncoding` (issue 15). These tests hold the cached path to the work it replaced:
//! the same logits bit for bit, the same gradients, and no keys handed to the wrong agent or
//! to the wrong batch rows.

use candle::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use icod_distill::model::{Agent, AgentConfig, StepInputs, TextEncoding};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn agent(seed: u64) -> (Agent, VarMap) {
    let cfg = AgentConfig::preset("tiny-m").unwrap();
    Agent::build(&cfg, seed, &Device::Cpu).unwrap()
}

/// `TextEncoding` over the same tensors with an empty cache: each step projects F_I itself,
/// as every step did before the cache.
fn uncached(text: &TextEncoding) -> TextEncoding {
    TextEncoding::new(text.hidden.clone(), text.attn.clone(), text.mask.clone())
}

/// Seeded step inputs for `batch` episodes and `agent`'s encoding of their instructions.
fn encoded(agent: &Agent, batch: usize) -> (StepInputs, TextEncoding) {
    let x = StepInputs::new(agent, batch).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let text = agent
        .encode_text(&x.tokens, &x.text_mask, false, &mut rng)
        .unwrap();
    (x, text)
}

/// Every decision's logits, the same bits in both.
fn assert_same_logits(a: &[Tensor], b: &[Tensor]) {
    assert_eq!(a.len(), b.len());
    for (d, (x, y)) in a.iter().zip(b).enumerate() {
        assert_eq!(bits(x), bits(y), "decision {d}");
    }
}

fn bits(t: &Tensor) -> Vec<u32> {
    let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    v.into_iter().map(f32::to_bits).collect()
}

/// `decisions` steps on one episode batch; each decision gets the text from `text_for`.
/// Returns the logits of every decision and their summed loss.
fn rollout(
    agent: &Agent,
    x: &StepInputs,
    text_for: &dyn Fn(usize) -> TextEncoding,
    decisions: usize,
    train: bool,
) -> (Vec<Tensor>, Tensor) {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let batch = x.tokens.dim(0).unwrap();
    let mut mem = agent.initial_mem(batch, &Device::Cpu).unwrap();
    let mut logits = Vec::new();
    let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu).unwrap();
    for d in 0..decisions {
        let pano = agent.encode_panorama(&x.pano, train, &mut rng).unwrap();
        let graph = x.graph(&pano, &mem).unwrap();
        let out = agent
            .step(&text_for(d), &pano, &graph, train, &mut rng)
            .unwrap();
        // −log p of [STOP] and of the second candidate node, and a small knowledge loss as
        // MAKD adds, so that every variable has a say.
        let logp = candle_nn::ops::log_softmax(&out.logits, 1).unwrap();
        let second_candidate = 2 + x.node_visited.dim(1).unwrap() - x.candidates();
        let picked = (logp.narrow(1, 0, 1).unwrap().sum_all().unwrap()
            + logp
                .narrow(1, second_candidate, 1)
                .unwrap()
                .sum_all()
                .unwrap())
        .unwrap();
        let mut kd = out.new_mem.sqr().unwrap().mean_all().unwrap();
        for t in out.knowledge.tensors() {
            kd = (kd + t.sqr().unwrap().mean_all().unwrap()).unwrap();
        }
        loss = (loss - picked + (kd * 1e-3).unwrap()).unwrap();
        mem = out.new_mem;
        logits.push(out.logits);
    }
    (logits, loss)
}

#[test]
fn cached_keys_give_the_logits_of_projecting_at_every_step() {
    let (a, _vars) = agent(1);
    let (x, text) = encoded(&a, 3);
    let (cached, _) = rollout(&a, &x, &|_| text.clone(), 3, false);
    let (fresh, _) = rollout(&a, &x, &|_| uncached(&text), 3, false);
    assert_same_logits(&cached, &fresh);
}

#[test]
fn keys_cached_by_one_agent_are_not_used_by_another() {
    let (a, _va) = agent(1);
    let (b, _vb) = agent(2);
    let (x, text) = encoded(&a, 2);
    // `a` fills the cache with its own layers' keys; `b` then steps on the same encoding.
    rollout(&a, &x, &|_| text.clone(), 1, false);
    let (shared, _) = rollout(&b, &x, &|_| text.clone(), 2, false);
    let (own, _) = rollout(&b, &x, &|_| uncached(&text), 2, false);
    assert_same_logits(&shared, &own);
}

#[test]
fn selected_rows_carry_their_own_cached_keys() {
    let (a, _vars) = agent(1);
    let (x, text) = encoded(&a, 3);
    rollout(&a, &x, &|_| text.clone(), 1, false); // fills the cache for all three rows
    let rows = Tensor::new(&[2u32, 0], &Device::Cpu).unwrap();
    let selected = text.select_rows(&rows).unwrap();
    let pick = |t: &Tensor| t.index_select(&rows, 0).unwrap();
    let want = TextEncoding::new(pick(&text.hidden), pick(&text.attn), pick(&text.mask));
    assert_eq!(bits(&selected.hidden), bits(&want.hidden));
    let sub = StepInputs {
        tokens: pick(&x.tokens),
        text_mask: pick(&x.text_mask),
        pano: icod_distill::model::PanoInput {
            feats: pick(&x.pano.feats),
            angles: pick(&x.pano.angles),
            mask: pick(&x.pano.mask),
        },
        view_to_node: pick(&x.view_to_node),
        node_mask: pick(&x.node_mask),
        node_visited: pick(&x.node_visited),
        node_steps: pick(&x.node_steps),
        node_dist: pick(&x.node_dist),
    };
    let (from_cache, _) = rollout(&a, &sub, &|_| selected.clone(), 2, false);
    let (projected, _) = rollout(&a, &sub, &|_| uncached(&want), 2, false);
    for (d, (c, p)) in from_cache.iter().zip(&projected).enumerate() {
        let (c, p): (Vec<f32>, Vec<f32>) = (
            c.flatten_all().unwrap().to_vec1().unwrap(),
            p.flatten_all().unwrap().to_vec1().unwrap(),
        );
        for (i, (u, v)) in c.iter().zip(&p).enumerate() {
            assert!(
                (u - v).abs() <= 1e-5 * v.abs().max(1.0),
                "decision {d} [{i}]: {u} vs {v}"
            );
        }
    }
}

/// Training: the keys projected once receive the gradient of every decision, so the weights
/// get the sum the per-decision projections gave them — every variable, the text encoder's and
/// the key and value projections' included, none of them zero.
#[test]
fn cached_keys_pass_every_decisions_gradient_to_every_variable() {
    let grads_of = |cache: bool| {
        let (a, vars) = agent(3);
        let x = StepInputs::new(&a, 2).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let text = a
            .encode_text(&x.tokens, &x.text_mask, true, &mut rng)
            .unwrap();
        let text_for = |_| if cache { text.clone() } else { uncached(&text) };
        let (_, loss) = rollout(&a, &x, &text_for, 3, true);
        let grads = loss.backward().unwrap();
        let data = vars.data().lock().unwrap();
        let mut named: Vec<(String, Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        named.sort_by(|p, q| p.0.cmp(&q.0));
        named
            .into_iter()
            .map(|(name, v)| {
                let g: Vec<f32> = grads
                    .get(v.as_tensor())
                    .map(|g| g.flatten_all().unwrap().to_vec1().unwrap())
                    .unwrap_or_default();
                (name, g)
            })
            .collect::<Vec<_>>()
    };
    let (cached, projected) = (grads_of(true), grads_of(false));
    assert_eq!(cached.len(), projected.len());
    let mut checked_keys = 0;
    for ((name, c), (_, p)) in cached.iter().zip(&projected) {
        let scale = p.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{name}: no gradient");
        let worst = c.iter().zip(p).fold(0f32, |m, (u, v)| m.max((u - v).abs()));
        assert!(worst <= 1e-5 * scale, "{name}: off by {worst} of {scale}");
        checked_keys += name.contains("cross_attention.self.key") as usize;
    }
    assert!(
        checked_keys > 0,
        "no cross-attention key weight among the variables"
    );
}
