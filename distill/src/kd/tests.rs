//! Hand-computed checks of the MAKD losses, the weightings, MKTD and the combinator.

use candle::{DType, Device, Tensor, Var, D};
use candle_nn::{Linear, VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::model::{
    AbilityKnowledge, CrossAttention, DecisionKnowledge, MetaKnowledge, MASKED_LOGIT,
};

fn close(a: f32, b: f32, tol: f32) {
    assert!((a - b).abs() <= tol, "{a} vs {b} (tol {tol})");
}

fn vec1(t: &Tensor) -> Vec<f32> {
    t.to_vec1::<f32>().unwrap()
}

fn u8s(v: &[u8], shape: &[usize]) -> Tensor {
    Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
}

fn f32s(v: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
}

/// An encoder's knowledge with these attention maps (and zero features).
fn attn_knowledge(attn: Tensor, mask: Tensor, cross: Option<(Tensor, Tensor)>) -> AbilityKnowledge {
    let (b, t) = mask.dims2().unwrap();
    AbilityKnowledge {
        hidden: Tensor::zeros((b, t, 2), DType::F32, &Device::Cpu).unwrap(),
        pooled: None,
        attn,
        cross_attn: cross.map(|(probs, text_mask)| CrossAttention { probs, text_mask }),
        mask,
    }
}

fn self_attention_loss(s: &Tensor, t: &Tensor, mask: &Tensor, norm: KdNormalisation) -> Vec<f32> {
    let (s, t) = (
        attn_knowledge(s.clone(), mask.clone(), None),
        attn_knowledge(t.clone(), mask.clone(), None),
    );
    vec1(&attention_loss(&s, &t, AttentionMaps::SelfAndCross, norm).unwrap())
}

/// Sample 0: T = 3 with the last token padded; valid diffs (−.5, .5, 1, −1) sum to 2.5 (the
/// paper's normalisation, one head) or average 2.5 / 4 = 0.625; the padded row and column hold
/// junk that must be ignored. Sample 1: one diff of 0.3 over 9 valid entries → 0.09, or
/// 0.09 / 9 = 0.01.
#[test]
fn attention_loss_hand_computed_and_masked() {
    #[rustfmt::skip]
    let s = f32s(&[
        0.5, 0.5, 3.0,
        1.0, 0.0, 3.0,
        7.0, 7.0, 7.0,
        0.3, 0.0, 0.0,
        0.0, 0.0, 0.0,
        0.0, 0.0, 0.0,
    ], &[2, 1, 3, 3]);
    #[rustfmt::skip]
    let t = f32s(&[
        1.0, 0.0, 0.0,
        0.0, 1.0, 0.0,
        0.0, 0.0, 0.0,
        0.0, 0.0, 0.0,
        0.0, 0.0, 0.0,
        0.0, 0.0, 0.0,
    ], &[2, 1, 3, 3]);
    let mask = u8s(&[1, 1, 0, 1, 1, 1], &[2, 3]);
    let mean = self_attention_loss(&s, &t, &mask, KdNormalisation::Mean);
    close(mean[0], 0.625, 1e-6);
    close(mean[1], 0.01, 1e-6);
    let sum = self_attention_loss(&s, &t, &mask, KdNormalisation::Sum);
    close(sum[0], 2.5, 1e-6);
    close(sum[1], 0.09, 1e-6);
}

/// Student 2 heads vs teacher 1 head (and the reverse): only head 0 is compared, 0.625 both
/// ways, whatever the extra head holds; summed over entries and divided by the one head
/// compared, 2.5.
#[test]
fn attention_heads_truncated_to_smaller_count() {
    let two = f32s(&[0.5, 0.5, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0], &[1, 2, 2, 2]);
    let one = f32s(&[1.0, 0.0, 0.0, 1.0], &[1, 1, 2, 2]);
    let mask = u8s(&[1, 1], &[1, 2]);
    for (a, b) in [(&two, &one), (&one, &two)] {
        close(
            self_attention_loss(a, b, &mask, KdNormalisation::Mean)[0],
            0.625,
            1e-6,
        );
        close(
            self_attention_loss(a, b, &mask, KdNormalisation::Sum)[0],
            2.5,
            1e-6,
        );
    }
}

/// A cross-modal encoder: self-attention as above (squares 2.5 over 4 entries) and a
/// cross-attention from its two tokens to three words, the last padded: diffs (.5, −.5) and
/// (0, 0) on the real words → squares 0.5 over 4 entries; the padded word's column holds junk.
/// Self and cross as one map: summed 3.0, averaged 3.0 / 8 = 0.375; self only (the old rule):
/// 2.5 and 0.625. Two heads compared halve the summed form.
#[test]
fn attention_loss_covers_the_cross_attention_to_the_instruction() {
    let s_self = f32s(&[0.5, 0.5, 1.0, 0.0], &[1, 1, 2, 2]);
    let t_self = f32s(&[1.0, 0.0, 0.0, 1.0], &[1, 1, 2, 2]);
    let s_cross = f32s(&[0.5, 0.5, 9.0, 0.2, 0.8, 9.0], &[1, 1, 2, 3]);
    let t_cross = f32s(&[1.0, 0.0, 0.0, 0.2, 0.8, 0.0], &[1, 1, 2, 3]);
    let mask = u8s(&[1, 1], &[1, 2]);
    let words = u8s(&[1, 1, 0], &[1, 3]);
    let s = attn_knowledge(s_self, mask.clone(), Some((s_cross, words.clone())));
    let t = attn_knowledge(t_self, mask, Some((t_cross, words)));
    let loss = |maps, norm| vec1(&attention_loss(&s, &t, maps, norm).unwrap())[0];
    close(
        loss(AttentionMaps::SelfAndCross, KdNormalisation::Sum),
        3.0,
        1e-6,
    );
    close(
        loss(AttentionMaps::SelfAndCross, KdNormalisation::Mean),
        0.375,
        1e-6,
    );
    close(
        loss(AttentionMaps::SelfOnly, KdNormalisation::Sum),
        2.5,
        1e-6,
    );
    close(
        loss(AttentionMaps::SelfOnly, KdNormalisation::Mean),
        0.625,
        1e-6,
    );
    // Both maps with two identical heads: the squares double, and so do the heads.
    let twice = |k: &AbilityKnowledge| {
        let cross = k.cross_attn.as_ref().unwrap();
        attn_knowledge(
            Tensor::cat(&[&k.attn, &k.attn], 1).unwrap(),
            k.mask.clone(),
            Some((
                Tensor::cat(&[&cross.probs, &cross.probs], 1).unwrap(),
                cross.text_mask.clone(),
            )),
        )
    };
    let (s2, t2) = (twice(&s), twice(&t));
    let sum = attention_loss(&s2, &t2, AttentionMaps::SelfAndCross, KdNormalisation::Sum);
    close(vec1(&sum.unwrap())[0], 3.0, 1e-6);
}

/// W = [[2], [−1]], b = [.5, 0]: token 0 (x = 1) → (2.5, −1) vs teacher (2, 1): diffs
/// (.5, −2) → squares 4.25 (summed, the paper's) or 4.25 / (1 token · 2 dims) = 2.125
/// (averaged); token 1 is padding.
#[test]
fn feature_loss_hand_computed() {
    let w = f32s(&[2.0, -1.0], &[2, 1]);
    let b = f32s(&[0.5, 0.0], &[2]);
    let proj = Linear::new(w, Some(b));
    let s = f32s(&[1.0, 5.0], &[1, 2, 1]);
    let t = f32s(&[2.0, 1.0, -8.0, 9.0], &[1, 2, 2]);
    let mask = u8s(&[1, 0], &[1, 2]);
    let loss =
        |norm| vec1(&feature_loss(&s, &t, &mask, &proj, ProjectionSide::Learner, norm).unwrap())[0];
    close(loss(KdNormalisation::Mean), 2.125, 1e-6);
    close(loss(KdNormalisation::Sum), 4.25, 1e-6);
}

/// S3's teacher (the public code): its own features (the test above's teacher, width 2)
/// against the student's (width 1) projected up by the student's projection, detached. Same
/// pair, so the same 4.25 summed / 2.125 averaged; the gradient reaches the teacher's features,
/// 2·(FT_T − proj(FT_S)) = (−1, 4) at the valid token and 0 at the padding, and neither the
/// projection nor the student's features.
#[test]
fn s3_teacher_feature_loss_uses_the_students_projection_detached() {
    let w = Var::from_tensor(&f32s(&[2.0, -1.0], &[2, 1])).unwrap();
    let b = f32s(&[0.5, 0.0], &[2]);
    let proj = Linear::new(w.as_tensor().clone(), Some(b));
    let student = Var::from_tensor(&f32s(&[1.0, 5.0], &[1, 2, 1])).unwrap();
    let teacher = Var::from_tensor(&f32s(&[2.0, 1.0, -8.0, 9.0], &[1, 2, 2])).unwrap();
    let mask = u8s(&[1, 0], &[1, 2]);
    let loss = |norm| {
        feature_loss(
            teacher.as_tensor(),
            student.as_tensor(),
            &mask,
            &proj,
            ProjectionSide::Partner,
            norm,
        )
        .unwrap()
    };
    close(vec1(&loss(KdNormalisation::Mean))[0], 2.125, 1e-6);
    let sum = loss(KdNormalisation::Sum);
    close(vec1(&sum)[0], 4.25, 1e-6);
    let grads = sum.sum_all().unwrap().backward().unwrap();
    let g = grads.get(teacher.as_tensor()).expect("the teacher learns");
    assert_eq!(
        g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        [-1.0, 4.0, 0.0, 0.0]
    );
    assert!(
        grads.get(w.as_tensor()).is_none(),
        "the projection is the student's"
    );
    assert!(
        grads.get(student.as_tensor()).is_none(),
        "the student is detached"
    );
}

/// τ = 2, teacher (2, 0), student (0, 0): p_T = (σ(1), 1 − σ(1)), KL = ln 2 − H(p_T)
/// = 0.693147 − 0.582203 = 0.110944, × τ² = 0.443776. A third, masked candidate changes nothing.
#[test]
fn behaviour_kl_hand_computed_and_ignores_masked() {
    let mask = u8s(&[1, 1, 0], &[1, 3]);
    let t = f32s(&[2.0, 0.0, 5.0], &[1, 3]);
    let s = f32s(&[0.0, 0.0, -3.0], &[1, 3]);
    let kl = vec1(&behaviour_kl(&s, &t, &mask, 2.0).unwrap())[0];
    close(kl, 0.443776, 1e-5);
    for masked in [MASKED_LOGIT, 100.0, -50.0] {
        let t2 = f32s(&[2.0, 0.0, masked], &[1, 3]);
        let s2 = f32s(&[0.0, 0.0, -masked], &[1, 3]);
        close(
            vec1(&behaviour_kl(&s2, &t2, &mask, 2.0).unwrap())[0],
            kl,
            1e-6,
        );
    }
}

#[test]
fn behaviour_kl_zero_for_equal_logits() {
    let mask = u8s(&[1, 1, 1, 0, 1, 1, 0, 0], &[2, 4]);
    let logits = f32s(&[0.3, -1.0, 2.0, MASKED_LOGIT, 1.0, 4.0, 9.0, 9.0], &[2, 4]);
    for tau in [1.0, 2.0, 4.0] {
        for v in vec1(&behaviour_kl(&logits, &logits, &mask, tau).unwrap()) {
            assert_eq!(v, 0.0);
        }
    }
}

/// Teacher logits (0, ln 3): p = (.25, .75). Target 1: CE = −ln .75 = 0.287682,
/// γ = exp(−0.7·0.287682) = 0.817604. Target 0: CE = ln 4, γ = .25^0.7 = 0.378929.
#[test]
fn mktd_gamma_hand_computed_and_beta_zero() {
    let t = f32s(
        &[0.0, 3f32.ln(), MASKED_LOGIT, 0.0, 3f32.ln(), MASKED_LOGIT],
        &[2, 3],
    );
    let targets = Tensor::new(&[1u32, 0], &Device::Cpu).unwrap();
    let g = vec1(&mktd_gamma(&t, &targets, 0.7).unwrap());
    close(g[0], 0.817604, 1e-5);
    close(g[1], 0.378929, 1e-5);
    let g0 = vec1(&mktd_gamma(&t, &targets, 0.0).unwrap());
    assert_eq!(g0, vec![1.0, 1.0]);
}

#[test]
fn mkrw_sums_to_k_and_averages_k_over_m() {
    let (m, k) = (5usize, 5.0f64);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let draws = 20_000;
    let mut mean = vec![0f64; m];
    let first = mkrw_weights(m, k, 4.0, &mut rng);
    assert_ne!(
        first,
        mkrw_weights(m, k, 4.0, &mut rng),
        "drawn afresh each call"
    );
    for _ in 0..draws {
        let l = mkrw_weights(m, k, 4.0, &mut rng);
        assert_eq!(l.len(), m);
        assert!(l.iter().all(|&x| x > 0.0));
        close(l.iter().sum::<f32>(), k as f32, 1e-4);
        for (acc, x) in mean.iter_mut().zip(&l) {
            *acc += *x as f64 / draws as f64;
        }
    }
    let expect = k / m as f64;
    for mu in mean {
        assert!(
            (mu - expect).abs() <= 0.02 * expect,
            "mean {mu} vs {expect}"
        );
    }
    // Same seed, same stream.
    let mut a = ChaCha8Rng::seed_from_u64(3);
    let mut b = ChaCha8Rng::seed_from_u64(3);
    assert_eq!(
        mkrw_weights(3, 5.0, 4.0, &mut a),
        mkrw_weights(3, 5.0, 4.0, &mut b)
    );
}

/// Norms (1, 2, 4) → 1/g = (1, .5, .25), sum 1.75, × 3/1.75 = (1.714286, .857143, .428571).
/// A zero norm gets the neutral 1; (0, 1, 3) → (1, 1.5, .5).
#[test]
fn grad_adjust_and_equal_weights() {
    let w = grad_adjust_weights(&[1.0, 2.0, 4.0]);
    for (a, b) in w.iter().zip([1.714286, 0.857143, 0.428571]) {
        close(*a, b, 1e-5);
    }
    let w = grad_adjust_weights(&[0.0, 1.0, 3.0]);
    for (a, b) in w.iter().zip([1.0, 1.5, 0.5]) {
        close(*a, b, 1e-5);
    }
    assert_eq!(equal_weights(3), vec![1.0; 3]);
}

/// L_a = (1, 3), L_b = (2, 2), γ = (1, .5), λ = (2, .5), CE = 4, α = .5:
/// mean γL = (1.25, 1.5), KD = 2·1.25 + .5·1.5 = 3.25, total = .5·3.25 + .5·4 = 3.625.
#[test]
fn combine_hand_computed() {
    let per = vec![
        (Ability::Text, f32s(&[1.0, 3.0], &[2])),
        (Ability::Decision, f32s(&[2.0, 2.0], &[2])),
    ];
    let out = combine(
        &per,
        &f32s(&[2.0, 0.5], &[2]),
        &f32s(&[1.0, 0.5], &[2]),
        &Tensor::new(4f32, &Device::Cpu).unwrap(),
        0.5,
    )
    .unwrap();
    close(out.total.to_scalar::<f32>().unwrap(), 3.625, 1e-6);
    close(out.kd, 3.25, 1e-6);
    close(out.ce, 4.0, 1e-6);
    assert_eq!(out.components[0].0, Ability::Text);
    close(out.components[0].1, 1.25, 1e-6);
    close(out.components[1].1, 1.5, 1e-6);
    assert_eq!(out.lambda, vec![2.0, 0.5]);
    // No abilities: CE only.
    let none = combine(
        &[],
        &Tensor::zeros(0, DType::F32, &Device::Cpu).unwrap(),
        &f32s(&[1.0, 1.0], &[2]),
        &Tensor::new(4f32, &Device::Cpu).unwrap(),
        0.5,
    )
    .unwrap();
    close(none.total.to_scalar::<f32>().unwrap(), 2.0, 1e-6);
}

fn var(rng: &mut ChaCha8Rng, shape: &[usize]) -> Var {
    use rand_distr::{Distribution, StandardNormal};
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Var::from_tensor(&f32s(&v, shape)).unwrap()
}

/// A hand-built step's knowledge whose every tensor is a function of a fresh Var.
fn knowledge(rng: &mut ChaCha8Rng, heads: usize, hidden: usize) -> (MetaKnowledge, Vec<Var>) {
    let (b, t, c) = (2, 3, 4);
    let mut vars = Vec::new();
    let mask = u8s(&[1, 1, 0, 1, 1, 1], &[b, t]);
    let mut enc = |vars: &mut Vec<Var>| {
        let h = var(rng, &[b, t, hidden]);
        let a = var(rng, &[b, heads, t, t]);
        let k = AbilityKnowledge {
            hidden: h.as_tensor().clone(),
            pooled: None,
            attn: candle_nn::ops::softmax(a.as_tensor(), D::Minus1).unwrap(),
            cross_attn: None,
            mask: mask.clone(),
        };
        vars.push(h);
        vars.push(a);
        k
    };
    let text = enc(&mut vars);
    let visual = enc(&mut vars);
    let local = enc(&mut vars);
    let global = enc(&mut vars);
    let lv = var(rng, &[b, c]);
    let dmask = u8s(&[1, 1, 1, 0, 1, 0, 1, 1], &[b, c]);
    let neg = Tensor::full(MASKED_LOGIT, (b, c), &Device::Cpu).unwrap();
    let logits = dmask.where_cond(lv.as_tensor(), &neg).unwrap();
    vars.push(lv);
    let decision = DecisionKnowledge {
        logits,
        mask: dmask,
        fuse_weight: Tensor::full(0.5f32, (b, 1), &Device::Cpu).unwrap(),
    };
    (
        MetaKnowledge {
            text,
            visual,
            local,
            global,
            decision,
        },
        vars,
    )
}

/// Full MAKD + MKRW + MKTD + combine on hand-built knowledge: the teacher's Vars get no gradient,
/// every student Var and every projection Var gets a non-zero one, projections live only in
/// the KD VarMap, and learned weights get a gradient too.
#[test]
fn gradients_reach_student_and_projections_not_teacher() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (student, s_vars) = knowledge(&mut rng, 2, 4);
    let (teacher, t_vars) = knowledge(&mut rng, 3, 6);
    let cfg = KdConfig::default();
    cfg.validate().unwrap();
    let abilities = cfg.enabled_abilities();
    assert_eq!(abilities.len(), 5);
    let kd_map = VarMap::new();
    let proj = KdProjections::seeded(&kd_map, &abilities, 4, 6, 11, &Device::Cpu).unwrap();
    let learned = LearnedWeights::new(
        VarBuilder::from_varmap(&kd_map, DType::F32, &Device::Cpu),
        5,
        5.0,
    )
    .unwrap();
    let names: Vec<String> = kd_map.data().lock().unwrap().keys().cloned().collect();
    assert_eq!(names.len(), 4 * 2 + 1);
    assert!(names
        .iter()
        .all(|n| n.starts_with("kd_proj.") || n.starts_with("kd_weights.")));
    for a in ["text", "visual", "local", "global"] {
        assert!(names.contains(&format!("kd_proj.{a}.weight")));
        assert!(names.contains(&format!("kd_proj.{a}.bias")));
    }

    let per = makd_losses(&cfg, &student, &teacher, &proj).unwrap();
    assert_eq!(per.iter().map(|(a, _)| *a).collect::<Vec<_>>(), abilities);
    for (_, l) in &per {
        assert_eq!(l.dims(), &[2]);
        assert!(vec1(l).iter().all(|x| x.is_finite() && *x > 0.0));
    }
    let targets = Tensor::new(&[0u32, 2], &Device::Cpu).unwrap();
    let gamma = mktd_gamma(&teacher.decision.logits, &targets, cfg.beta).unwrap();
    let ce = {
        let logp = candle_nn::ops::log_softmax(&student.decision.logits, D::Minus1).unwrap();
        logp.gather(&targets.unsqueeze(1).unwrap(), 1)
            .unwrap()
            .neg()
            .unwrap()
            .mean_all()
            .unwrap()
    };
    for lambda in [
        learned.weights().unwrap(),
        f32s(&mkrw_weights(5, 5.0, 4.0, &mut rng), &[5]),
    ] {
        let out = combine(&per, &lambda, &gamma, &ce, cfg.alpha).unwrap();
        let grads = out.total.backward().unwrap();
        for v in &t_vars {
            assert!(
                grads.get(v.as_tensor()).is_none(),
                "teacher var got a gradient"
            );
        }
        let nonzero =
            |t: &Tensor| grad_abs_sum(&grads, t).unwrap().expect("missing gradient") > 0.0;
        for v in &s_vars {
            assert!(nonzero(v.as_tensor()), "student var without gradient");
        }
        for v in kd_map.all_vars() {
            if v.as_tensor().id() == learned.logits().id() {
                continue;
            }
            assert!(nonzero(v.as_tensor()), "projection var without gradient");
        }
    }
    // Only the learned-weights pass reaches θ; do it once more to check.
    let out = combine(&per, &learned.weights().unwrap(), &gamma, &ce, 0.5).unwrap();
    let grads = out.total.backward().unwrap();
    let g = grad_abs_sum(&grads, learned.logits()).unwrap();
    assert!(g.is_some_and(|g| g > 0.0), "{g:?}");
    let lw = vec1(&learned.weights().unwrap());
    for w in lw {
        close(w, 1.0, 1e-6);
    }
}

#[test]
fn config_defaults_serde_and_validation_names_field() {
    let cfg: KdConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(cfg, KdConfig::default());
    assert_eq!(cfg.alpha, 0.5);
    assert_eq!(cfg.tau, 2.0);
    assert_eq!(cfg.weighting, Weighting::Mkrw);
    assert_eq!(
        (cfg.mkrw_k, cfg.mkrw_temperature, cfg.beta),
        (5.0, 4.0, 0.7)
    );
    cfg.validate().unwrap();
    let g: KdConfig =
        serde_json::from_str(r#"{"weighting": "grad-adjust", "abilities": {"text": false}}"#)
            .unwrap();
    assert_eq!(g.weighting, Weighting::GradAdjust);
    assert!(!g.abilities.text && g.abilities.visual);
    assert_eq!(g.enabled_abilities().len(), 4);
    assert!(serde_json::from_str::<KdConfig>(r#"{"alpah": 0.5}"#).is_err());
    assert!(serde_json::from_str::<KdConfig>(r#"{"kinds": {"atn": true}}"#).is_err());
    assert!(serde_json::from_str::<KdConfig>(r#"{"weighting": "random"}"#).is_err());

    let bad = |f: &dyn Fn(&mut KdConfig)| {
        let mut c = KdConfig::default();
        f(&mut c);
        let e = c.validate().unwrap_err();
        assert!(e.to_string().contains(e.field()), "{e}");
        e.field()
    };
    assert_eq!(bad(&|c| c.alpha = 1.5), "alpha");
    assert_eq!(bad(&|c| c.tau = 0.0), "tau");
    assert_eq!(bad(&|c| c.mkrw_k = -1.0), "mkrw_k");
    assert_eq!(bad(&|c| c.mkrw_temperature = f64::NAN), "mkrw_temperature");
    assert_eq!(bad(&|c| c.beta = -0.1), "beta");
    assert_eq!(
        bad(&|c| {
            c.kinds.attn = false;
            c.kinds.feat = false;
        }),
        "kinds"
    );
    assert_eq!(bad(&|c| c.kinds.logits = false), "kinds.logits");
    // The "no ability" ablation is valid.
    let none = KdConfig {
        abilities: AbilitySwitches {
            text: false,
            visual: false,
            local: false,
            global: false,
            decision: false,
        },
        ..KdConfig::default()
    };
    none.validate().unwrap();
    assert!(none.enabled_abilities().is_empty());
}

/// MKRW per decision: one row of five weights per decision, each summing to K, the same
/// draws as five-ability `mkrw_weights` calls in a row.
#[test]
fn mkrw_decision_weights_draw_five_per_decision() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let rows = mkrw_decision_weights(3, 5.0, 4.0, &mut rng);
    assert_eq!(rows.len(), 3);
    let mut again = ChaCha8Rng::seed_from_u64(4);
    for row in &rows {
        close(row.iter().sum::<f32>(), 5.0, 1e-5);
        assert_eq!(row.to_vec(), mkrw_weights(5, 5.0, 4.0, &mut again));
    }
    assert_ne!(rows[0], rows[1], "a new draw per decision");
}

/// The visual ability's L_feat with the GAA-pooled panorama: a zero projection makes each term
/// the teacher's squares. Per view (sample 0, tokens 0 and 1 real): Σ t² over them; pooled:
/// 1² + 2²; the two averaged. Without `visual_pooled`, the per-view term alone.
#[test]
fn visual_feature_kd_averages_the_views_and_the_pooled_panorama() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let (mut student, _) = knowledge(&mut rng, 1, 2);
    let (mut teacher, _) = knowledge(&mut rng, 1, 2);
    student.visual.pooled = Some(f32s(&[9.0, 9.0, 9.0, 9.0], &[2, 2]));
    teacher.visual.pooled = Some(f32s(&[1.0, 2.0, 0.0, 3.0], &[2, 2]));
    let proj = KdProjections::new(
        VarBuilder::zeros(DType::F32, &Device::Cpu),
        &[Ability::Visual],
        2,
        2,
    )
    .unwrap();
    let mut cfg = KdConfig::default();
    (
        cfg.abilities.text,
        cfg.abilities.local,
        cfg.abilities.global,
    ) = (false, false, false);
    cfg.abilities.decision = false;
    cfg.kinds.attn = false;
    let per_view: Vec<f32> = {
        let t = teacher.visual.hidden.sqr().unwrap().sum(2).unwrap();
        let m = teacher.visual.mask.to_dtype(DType::F32).unwrap();
        vec1(&(t * m).unwrap().sum(1).unwrap())
    };
    let visual = |cfg: &KdConfig| {
        let losses = makd_losses(cfg, &student, &teacher, &proj).unwrap();
        assert_eq!(losses.len(), 1);
        vec1(&losses[0].1)
    };
    let both = visual(&cfg);
    close(both[0], (per_view[0] + 5.0) / 2.0, 1e-5);
    close(both[1], (per_view[1] + 9.0) / 2.0, 1e-5);
    cfg.visual_pooled = false;
    let views_only = visual(&cfg);
    close(views_only[0], per_view[0], 1e-5);
    close(views_only[1], per_view[1], 1e-5);
}
