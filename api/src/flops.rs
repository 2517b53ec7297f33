//! Analytic FLOPs of one decision step, for `icod profile` and the paper's Table 3 comparison.
//!
//! Counted: every matrix product of the forward pass — linear layers and the two products of
//! each attention (QKᵀ and PV) — with one multiply-add = 2 FLOPs. Not counted: layer norms,
//! softmax, activations, embedding look-ups and other element-wise work (a few percent at these
//! sizes). The paper measured with `thop` at batch 8, instruction length 44, 3 candidate nodes
//! and 6 visited nodes ([`PAPER_SETTING`]); its "FLOPs" include the text encoder, which a real
//! rollout runs once per episode, so [`ModuleCounts::text`] is reported separately.
//!
//! The paper's count of a step also includes the cross-modal layers' key and value projections
//! of the instruction, which DUET computes at every decision and icod once per episode (the
//! text encoding keeps them). What icod's benches divide by their time is the work icod does:
//! [`episode_flops`] once per episode and [`decision_flops`] per decision.
//!
//! Pure arithmetic on an [`AgentConfig`], so it lives in the wire crate: the server (which has no
//! candle) computes GFLOPs of a chain's models from their configs, and `icod_distill::model`
//! re-exports it for `icod profile` and `icod report`.

use crate::agent::{AgentConfig, ModuleCounts, PANO_VIEWS};

/// The paper's measuring point (Sec. 5.2, "Comparisons with State-of-the-Arts").
pub const PAPER_SETTING: StepShape = StepShape {
    batch: 8,
    text_len: 44,
    cands: 3,
    visited: 6,
};

/// The sizes one decision step is measured at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepShape {
    pub batch: usize,
    /// Instruction tokens.
    pub text_len: usize,
    /// Candidate (unvisited, navigable) nodes; each is one node of the global map.
    pub cands: usize,
    /// Visited nodes of the global map (including the current one).
    pub visited: usize,
}

/// FLOPs per module of one step at `shape`: the text encoder once, the panorama encoder over the
/// 36 views, the local encoder over [STOP], [MEM] and the views, the global encoder over [STOP],
/// [MEM] and `visited + cands` nodes, and the decision head.
pub fn flops_per_step(cfg: &AgentConfig, shape: StepShape) -> ModuleCounts {
    let h = cfg.hidden as u64;
    let i = cfg.intermediate as u64;
    let a = cfg.angle_dim as u64;
    let b = shape.batch as u64;
    let lt = shape.text_len as u64;
    let v = PANO_VIEWS as u64;
    let nodes = (shape.cands + shape.visited) as u64;
    // 2 FLOPs per multiply-add of an (n × inp) · (inp × out) product.
    let lin = |n: u64, inp: u64, out: u64| 2 * n * inp * out;
    // Attention of n queries over m keys: Q and output projections on the queries, K and V on
    // the keys, and the QKᵀ and PV products.
    let attn = |n: u64, m: u64| lin(n, h, h) * 2 + lin(m, h, h) * 2 + 2 * (2 * n * m * h);
    let ffn = |n: u64| lin(n, h, i) + lin(n, i, h);
    let self_layer = |n: u64| attn(n, n) + ffn(n);
    let cross_layer = |n: u64| attn(n, lt) + attn(n, n) + ffn(n);
    let head = |n: u64| lin(n, h, h) + lin(n, h, 1);

    let text = cfg.text_layers as u64 * self_layer(lt);
    let visual = lin(v, cfg.feat_dim as u64, h)
        + lin(v, a, h)
        + cfg.pano_layers as u64 * self_layer(v)
        + 2 * (2 * v * h); // GAA: scores and the weighted sum
    let t_local = v + 2;
    let local =
        lin(v, h, h) + lin(v, a, h) + cfg.cross_layers as u64 * cross_layer(t_local) + head(v + 1);
    let t_global = nodes + 2;
    let global =
        lin(nodes, h, h) + cfg.cross_layers as u64 * cross_layer(t_global) + head(nodes + 1);
    let decision = lin(1, 2 * h, 2 * h) + lin(1, 2 * h, 1) + 2 * (v * nodes); // + view→node map
    ModuleCounts {
        text: b * text,
        visual: b * visual,
        local: b * local,
        global: b * global,
        decision: b * decision,
    }
}

/// FLOPs of the cross-modal layers' key and value projections of the instruction at `shape`, in
/// both the local and the global encoder: part of [`ModuleCounts::local`] and
/// [`ModuleCounts::global`], as the paper counts a step.
pub fn text_keys_flops(cfg: &AgentConfig, shape: StepShape) -> u64 {
    let h = cfg.hidden as u64;
    let projections = 2 * 2 * cfg.cross_layers as u64; // K and V, in two encoders
    shape.batch as u64 * projections * 2 * shape.text_len as u64 * h * h
}

/// FLOPs icod spends once per episode at `shape`: the text encoder, and the cross-modal layers'
/// projections of its output, which the text encoding keeps for every decision.
pub fn episode_flops(cfg: &AgentConfig, shape: StepShape) -> u64 {
    flops_per_step(cfg, shape).text + text_keys_flops(cfg, shape)
}

/// FLOPs icod spends on each decision at `shape`: the paper's step without what
/// [`episode_flops`] counts.
pub fn decision_flops(cfg: &AgentConfig, shape: StepShape) -> u64 {
    flops_per_step(cfg, shape).total() - episode_flops(cfg, shape)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flops_scale_like_the_paper() {
        // Table 3 GFLOPs: L 65.98, B 16.69 (25.3 %), M 7.52 (11.4 %), S 2.03 (3.08 %).
        let g = |name: &str| {
            flops_per_step(&AgentConfig::preset(name).unwrap(), PAPER_SETTING).total() as f64 / 1e9
        };
        let l = g("paper-l");
        assert!((l - 65.98).abs() / 65.98 < 0.2, "paper-l: {l:.2} GFLOPs");
        for (name, paper) in [("paper-b", 0.253), ("paper-m", 0.114), ("paper-s", 0.0308)] {
            let r = g(name) / l;
            assert!(
                (r - paper).abs() < 0.03,
                "{name}: {r:.3} of L (paper {paper})"
            );
        }
    }

    #[test]
    fn flops_grow_with_every_input_size() {
        let cfg = AgentConfig::preset("tiny-l").unwrap();
        let base = flops_per_step(&cfg, PAPER_SETTING);
        let more = |s: StepShape| flops_per_step(&cfg, s);
        assert_eq!(
            more(StepShape {
                batch: 16,
                ..PAPER_SETTING
            })
            .total(),
            2 * base.total()
        );
        assert!(
            more(StepShape {
                text_len: 80,
                ..PAPER_SETTING
            })
            .text
                > base.text
        );
        assert!(
            more(StepShape {
                cands: 5,
                ..PAPER_SETTING
            })
            .global
                > base.global
        );
        assert!(
            more(StepShape {
                visited: 9,
                ..PAPER_SETTING
            })
            .global
                > base.global
        );
    }

    #[test]
    fn text_keys_are_counted_once_per_episode() {
        // tiny-l: hidden 64, one cross-modal layer per encoder; batch 8, 44 tokens:
        // 8 episodes × 4 projections (K, V; local, global) × 2 × 44 × 64 × 64.
        let cfg = AgentConfig::preset("tiny-l").unwrap();
        assert_eq!(
            text_keys_flops(&cfg, PAPER_SETTING),
            8 * 4 * 2 * 44 * 64 * 64
        );
        let step = flops_per_step(&cfg, PAPER_SETTING);
        assert_eq!(
            episode_flops(&cfg, PAPER_SETTING),
            step.text + 8 * 4 * 2 * 44 * 64 * 64
        );
        assert_eq!(
            episode_flops(&cfg, PAPER_SETTING) + decision_flops(&cfg, PAPER_SETTING),
            step.total()
        );
        // A longer instruction costs a decision only its attention products (QKᵀ and PV of
        // 38 local and 11 global queries over 36 more keys, in one layer each, of width 64).
        let longer = StepShape {
            text_len: 80,
            ..PAPER_SETTING
        };
        assert_eq!(
            decision_flops(&cfg, longer) - decision_flops(&cfg, PAPER_SETTING),
            8 * 2 * 2 * (38 + 11) * 36 * 64
        );
    }
}
