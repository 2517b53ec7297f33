//! The agent: five meta-ability modules (Sec. 3.2) and their per-step inputs and outputs.

use candle::{bail, DType, Device, Module, Result, Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use rand::RngCore;

use super::knowledge::{AbilityKnowledge, CrossAttention, DecisionKnowledge, MetaKnowledge};
use super::layers::{
    as_mask, check_dims, dropout, encoder_layers, key_bias, linear, CrossLayer, CrossOut,
    Embedding, LayerNorm, Linear, PredictionHead,
};
use super::text::{TextEncoder, TextEncoding};
use super::visual::{PanoEncoder, PanoEncoding, PanoInput};
use super::MASKED_LOGIT;
use icod_api::agent::AgentConfig;

// Token types of the cross-modal encoders' input tables: 0 and 1 are the mask values themselves
// (local: a view that leads nowhere / a navigable view; global: an unvisited / visited node),
// then [STOP] and [MEM].
const TYPE_STOP: usize = 2;
const TYPE_MEM: usize = 3;
const TOKEN_TYPES: usize = 4;
/// \[STOP\] and \[MEM\] precede the views/nodes in both cross-modal encoders.
const SPECIAL: usize = 2;

fn ones_mask(b: usize, n: usize, dev: &Device) -> Result<Tensor> {
    Tensor::ones((b, n), DType::U8, dev)
}

/// Head scores `[B, 2+K]` over \[STOP\], \[MEM\] and K tokens → logits `[B, 1+K]`: \[STOP\] then the
/// tokens (\[MEM\] is never an action).
fn drop_mem_score(scores: &Tensor, k: usize) -> Result<Tensor> {
    Tensor::cat(
        &[&scores.narrow(1, 0, 1)?, &scores.narrow(1, SPECIAL, k)?],
        1,
    )
}

/// The topological map and memory of one step, built by the caller from earlier encodings.
///
/// Node indices: node `k` (0-based, `k < N`) is logit `k + 1` of [`StepOutput::logits`]; logit 0
/// is stop. Pad batch elements with fewer nodes with `node_mask = 0`.
#[derive(Debug, Clone)]
pub struct GraphInput {
    /// For each view, the node it leads to `[B, V]` i64, −1 when it leads nowhere. Several views
    /// may lead to one node. A view with a node is a navigable view of the local encoder.
    pub view_to_node: Tensor,
    /// Node embeddings `[B, N, hidden]`: visited nodes their pooled panorama
    /// ([`PanoEncoding::pooled`] of the visit, the current node included — so the caller adds
    /// it after [`Agent::encode_panorama`] of this step), unvisited nodes the running mean of the
    /// view embeddings that saw them. May carry gradient.
    pub node_embeds: Tensor,
    /// Real nodes `[B, N]`.
    pub node_mask: Tensor,
    /// Visited nodes `[B, N]` (not selectable; the current node is visited).
    pub node_visited: Tensor,
    /// The step at which each node was last updated `[B, N]` u32 (clamped to `max_steps − 1`).
    pub node_steps: Tensor,
    /// Shortest-path distance (metres) from the current node to each node `[B, N]` f32.
    pub node_dist: Tensor,
    /// \[MEM\]: the previous step's [`StepOutput::new_mem`] `[B, hidden]`;
    /// [`Agent::initial_mem`] at the first step.
    pub mem: Tensor,
}

/// What one decision step returns.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// Fused logits `[B, N+1]`: 0 = stop, k = node k−1; invalid candidates are
    /// [`MASKED_LOGIT`], so their softmax probability is exactly 0.
    pub logits: Tensor,
    /// Valid candidates `[B, N+1]` u8: stop, and real unvisited nodes.
    pub mask: Tensor,
    /// \[MEM\] for the next step `[B, hidden]`.
    pub new_mem: Tensor,
    pub knowledge: MetaKnowledge,
}

/// The output of a cross-modal encoder before its head.
struct CrossResult {
    hidden: Tensor,
    last: CrossOut,
    mask: Tensor,
    text_mask: Tensor,
}

/// A stack of cross-modal layers over `[STOP], [MEM], tokens…`.
fn run_cross(
    layers: &[CrossLayer],
    mut x: Tensor,
    text: &TextEncoding,
    self_bias: &Tensor,
    mask: Tensor,
    train: bool,
    rng: &mut dyn RngCore,
) -> Result<CrossResult> {
    let text_bias = key_bias(&text.mask)?;
    let mut last = None;
    for layer in layers {
        let keys = text.keys_for(layer)?;
        let out = layer.forward(&x, &keys, &text_bias, self_bias, train, rng)?;
        x = out.hidden.clone();
        last = Some(out);
    }
    Ok(CrossResult {
        hidden: x,
        last: last.expect("validated: cross_layers >= 1"),
        mask,
        text_mask: text.mask.clone(),
    })
}

impl CrossResult {
    fn knowledge(&self) -> AbilityKnowledge {
        AbilityKnowledge {
            hidden: self.hidden.clone(),
            pooled: None,
            attn: self.last.self_attn.clone(),
            cross_attn: Some(CrossAttention {
                probs: self.last.cross_attn.clone(),
                text_mask: self.text_mask.clone(),
            }),
            mask: self.mask.clone(),
        }
    }
}

/// Local panoramic cross-modal matching (Sec. 3.2, Eqs. 5–6): tokens \[STOP\], \[MEM\] and the
/// views, LC_v = φ_l(F_v) + φ_lp(γ) + a navigable-view type embedding, then `cross_layers`
/// layers of cross-attention to F_I, self-attention and FFN; H_l scores \[STOP\] and every view.
/// Variables under `local.`.
#[derive(Debug, Clone)]
struct LocalEncoder {
    view: Linear,
    ang: Linear,
    types: Embedding,
    norm: LayerNorm,
    layers: Vec<CrossLayer>,
    /// Keeps its output bias: nodes the panorama does not reach get no local logit, so the
    /// bias sets how local candidates compare with them.
    head: PredictionHead,
    dropout: f32,
}

impl LocalEncoder {
    fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        let (h, eps) = (cfg.hidden, cfg.layer_norm_eps);
        let e = vb.pp("embeddings");
        let layers = encoder_layers(cfg.cross_layers, &vb, |vb| CrossLayer::new(vb, cfg))?;
        Ok(Self {
            view: linear(h, h, true, e.pp("view_linear"))?,
            ang: linear(cfg.angle_dim, h, true, e.pp("ang_linear"))?,
            types: Embedding::new(TOKEN_TYPES, h, e.pp("token_type_embeddings"))?,
            norm: LayerNorm::new(h, eps, e.pp("LayerNorm"))?,
            layers,
            head: PredictionHead::new(h, true, eps, vb.pp("head"))?,
            dropout: cfg.dropout,
        })
    }

    /// Returns the encoder result and the raw logits `[B, 1+V]` (\[STOP\], views).
    fn forward(
        &self,
        text: &TextEncoding,
        pano: &PanoEncoding,
        nav: &Tensor,
        mem: &Tensor,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<(CrossResult, Tensor)> {
        let (b, v, h) = pano.embeds.dims3()?;
        let views = (self.view.forward(&pano.embeds)? + self.ang.forward(&pano.angles)?)?
            .add(&self.types.forward(&nav.to_dtype(DType::U32)?)?)?;
        let stop = self.types.row(TYPE_STOP)?.broadcast_as((b, 1, h))?;
        let mem = mem
            .unsqueeze(1)?
            .broadcast_add(&self.types.row(TYPE_MEM)?)?;
        let x = Tensor::cat(&[&stop, &mem, &views], 1)?;
        let x = dropout(&self.norm.forward(&x)?, self.dropout, train, rng)?;
        let mask = Tensor::cat(&[&ones_mask(b, SPECIAL, x.device())?, &pano.mask], 1)?;
        let res = run_cross(&self.layers, x, text, &key_bias(&mask)?, mask, train, rng)?;
        let scores = self.head.forward(&res.hidden)?; // [B, 2+V]
        Ok((res, drop_mem_score(&scores, v)?))
    }
}

/// Global topological cross-modal location (Sec. 3.2, Eqs. 7–10): tokens \[STOP\], \[MEM\] and the
/// map's nodes, GC_v = φ_g(node) + step embedding + visited-type embedding; self-attention
/// logits get a learned per-head slope × the key node's graph distance from the agent (DUET's
/// `sprel_linear`, shared by all layers). H_g scores \[STOP\] and every node.
/// Variables under `global.`.
#[derive(Debug, Clone)]
struct GlobalEncoder {
    node: Linear,
    steps: Embedding,
    types: Embedding,
    norm: LayerNorm,
    /// `[heads, 1]`, no bias: a bias equal for every key cancels in softmax.
    dist: Linear,
    layers: Vec<CrossLayer>,
    /// No output bias: it would shift every candidate's logit alike.
    head: PredictionHead,
    dropout: f32,
    heads: usize,
}

impl GlobalEncoder {
    fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        let (h, eps) = (cfg.hidden, cfg.layer_norm_eps);
        let e = vb.pp("embeddings");
        let layers = encoder_layers(cfg.cross_layers, &vb, |vb| CrossLayer::new(vb, cfg))?;
        Ok(Self {
            node: linear(h, h, true, e.pp("node_linear"))?,
            steps: Embedding::new(cfg.max_steps, h, e.pp("step_embeddings"))?,
            types: Embedding::new(TOKEN_TYPES, h, e.pp("token_type_embeddings"))?,
            norm: LayerNorm::new(h, eps, e.pp("LayerNorm"))?,
            dist: linear(1, cfg.heads, false, vb.pp("dist_bias"))?,
            layers,
            head: PredictionHead::new(h, false, eps, vb.pp("head"))?,
            dropout: cfg.dropout,
            heads: cfg.heads,
        })
    }

    /// Returns the encoder result and the raw logits `[B, 1+N]` (\[STOP\], nodes).
    fn forward(
        &self,
        text: &TextEncoding,
        graph: &GraphInput,
        node_mask: &Tensor,
        visited: &Tensor,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<(CrossResult, Tensor)> {
        let (b, n, h) = graph.node_embeds.dims3()?;
        let dev = graph.node_embeds.device();
        let steps = graph
            .node_steps
            .to_dtype(DType::U32)?
            .minimum((self.steps.rows() - 1) as u32)?;
        let nodes = (self.node.forward(&graph.node_embeds)? + self.steps.forward(&steps)?)?
            .add(&self.types.forward(&visited.to_dtype(DType::U32)?)?)?;
        let stop = self.types.row(TYPE_STOP)?.broadcast_as((b, 1, h))?;
        let mem = graph
            .mem
            .unsqueeze(1)?
            .broadcast_add(&self.types.row(TYPE_MEM)?)?;
        let x = Tensor::cat(&[&stop, &mem, &nodes], 1)?;
        let x = dropout(&self.norm.forward(&x)?, self.dropout, train, rng)?;
        let mask = Tensor::cat(&[&ones_mask(b, SPECIAL, dev)?, node_mask], 1)?;
        // Distance of [STOP] and [MEM] is 0: the agent's own location.
        let dist = Tensor::cat(
            &[
                &Tensor::zeros((b, SPECIAL), DType::F32, dev)?,
                &graph.node_dist.to_dtype(DType::F32)?,
            ],
            1,
        )?; // [B, T]
        let dist_bias = self
            .dist
            .forward(&dist.unsqueeze(D::Minus1)?)? // [B, T, heads]
            .transpose(1, 2)?
            .unsqueeze(2)?; // [B, heads, 1, T]
        let self_bias = key_bias(&mask)?.broadcast_add(&dist_bias)?;
        debug_assert_eq!(self_bias.dim(1)?, self.heads);
        let res = run_cross(&self.layers, x, text, &self_bias, mask, train, rng)?;
        let scores = self.head.forward(&res.hidden)?; // [B, 2+N]
        Ok((res, drop_mem_score(&scores, n)?))
    }
}

/// Behavioural decision (Sec. 3.2, Eqs. 11–13), as DUET fuses: w = σ(MLP([global₀ ‖ local₀]))
/// from the two \[STOP\] states; fused = w·global + (1 − w)·local, with the local view logits
/// moved onto the nodes they lead to. Variables under `decision.`.
#[derive(Debug, Clone)]
struct Decision {
    fuse: PredictionHead,
}

impl Decision {
    fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        Ok(Self {
            fuse: PredictionHead::new(2 * cfg.hidden, true, cfg.layer_norm_eps, vb.pp("fuse"))?,
        })
    }

    /// The local logits on the nodes `[B, N]`: for each node, the log-sum-exp of the logits of
    /// the navigable views that lead to it (the probability mass of "go there", however many
    /// views show it; smooth, so every such view gets gradient, unlike a max); 0 — neutral — for
    /// nodes no view of this panorama leads to (frontier nodes further away).
    fn local_on_nodes(
        local_views: &Tensor,
        view_to_node: &Tensor,
        nav: &Tensor,
        n: usize,
    ) -> Result<Tensor> {
        let (b, v) = local_views.dims2()?;
        let dev = local_views.device();
        let ids = Tensor::arange(0i64, n as i64, dev)?.reshape((1, n, 1))?;
        let map = view_to_node
            .unsqueeze(1)?
            .broadcast_eq(&ids)?
            .broadcast_mul(&nav.unsqueeze(1)?)?; // [B, N, V] u8
        let x = local_views
            .unsqueeze(1)?
            .broadcast_as((b, n, v))?
            .contiguous()?;
        let x = map.where_cond(&x, &Tensor::full(MASKED_LOGIT, (b, n, v), dev)?)?;
        let m = x.max_keepdim(2)?.detach();
        let lse = (x.broadcast_sub(&m)?.exp()?.sum_keepdim(2)?.log()? + m)?.squeeze(2)?;
        let has_view = map.to_dtype(DType::F32)?.sum(2)?.gt(0.5)?;
        has_view.where_cond(&lse, &Tensor::zeros((b, n), DType::F32, dev)?)
    }
}

/// The VLN agent: a DUET/GOAT-style dual-scale graph transformer without GOAT's causal
/// modules. See [`crate::model`].
#[derive(Debug, Clone)]
pub struct Agent {
    cfg: AgentConfig,
    text: TextEncoder,
    visual: PanoEncoder,
    local: LocalEncoder,
    global: GlobalEncoder,
    decision: Decision,
}

impl Agent {
    /// Builds every module from `vb` (`text.`, `visual.`, `local.`, `global.`, `decision.`).
    /// With a fresh [`VarMap`] the variables start as constants: call
    /// [`super::init_varmap`] (or use [`Agent::build`]) before training.
    pub fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        cfg.validate().map_err(candle::Error::wrap)?;
        Ok(Self {
            cfg: cfg.clone(),
            text: TextEncoder::new(vb.pp("text"), cfg)?,
            visual: PanoEncoder::new(vb.pp("visual"), cfg)?,
            local: LocalEncoder::new(vb.pp("local"), cfg)?,
            global: GlobalEncoder::new(vb.pp("global"), cfg)?,
            decision: Decision::new(vb.pp("decision"), cfg)?,
        })
    }

    /// A freshly initialised f32 agent and its variables, reproducible from `seed`.
    pub fn build(cfg: &AgentConfig, seed: u64, device: &Device) -> Result<(Self, VarMap)> {
        let varmap = VarMap::new();
        let agent = Self::new(VarBuilder::from_varmap(&varmap, DType::F32, device), cfg)?;
        super::init_varmap(&varmap, cfg, seed)?;
        Ok((agent, varmap))
    }

    pub fn config(&self) -> &AgentConfig {
        &self.cfg
    }

    /// Trainable parameters (the analytic count, equal to the variables [`Agent::new`] made).
    pub fn param_count(&self) -> u64 {
        self.cfg.param_count()
    }

    /// \[MEM\] before the first step: zeros `[batch, hidden]`.
    pub fn initial_mem(&self, batch: usize, device: &Device) -> Result<Tensor> {
        Tensor::zeros((batch, self.cfg.hidden), DType::F32, device)
    }

    /// Encodes the instruction once per episode. `tokens [B, L]` (u32 or i64 ids < vocab_size,
    /// L ≤ max_text_len), `mask [B, L]` (nonzero = real token). An all-padding row is allowed
    /// (`--no-instructions`): attention to it is uniform, never NaN.
    pub fn encode_text(
        &self,
        tokens: &Tensor,
        mask: &Tensor,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<TextEncoding> {
        let _span = tracing::trace_span!("encode_text").entered();
        self.text.forward(tokens, mask, train, rng)
    }

    /// Encodes this step's panorama (the visual ability). Call before building the step's
    /// [`GraphInput`]: the current node's embedding is this encoding's `pooled`.
    pub fn encode_panorama(
        &self,
        pano: &PanoInput,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<PanoEncoding> {
        let _span = tracing::trace_span!("encode_panorama").entered();
        self.visual.forward(pano, train, rng)
    }

    /// One decision: local and global cross-modal encoders and the fused decision.
    pub fn step(
        &self,
        text: &TextEncoding,
        pano: &PanoEncoding,
        graph: &GraphInput,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<StepOutput> {
        let _span = tracing::trace_span!("step").entered();
        let (b, v, h) = pano.embeds.dims3()?;
        let (gb, n, gh) = graph.node_embeds.dims3()?;
        if (gb, gh) != (b, h) {
            bail!(
                "node embeddings are {:?}, expected [{b}, N, {h}]",
                graph.node_embeds.dims()
            )
        }
        if text.hidden.dim(0)? != b {
            bail!(
                "text batch {} differs from panorama batch {b}",
                text.hidden.dim(0)?
            )
        }
        check_dims("view_to_node", &graph.view_to_node, &[b, v])?;
        check_dims("node_mask", &graph.node_mask, &[b, n])?;
        check_dims("node_visited", &graph.node_visited, &[b, n])?;
        check_dims("node_steps", &graph.node_steps, &[b, n])?;
        check_dims("node_dist", &graph.node_dist, &[b, n])?;
        check_dims("mem", &graph.mem, &[b, h])?;

        let view_to_node = graph.view_to_node.to_dtype(DType::I64)?;
        let nav = view_to_node.ge(0i64)?.mul(&pano.mask)?; // [B, V] u8
        let node_mask = as_mask(&graph.node_mask)?;
        let visited = as_mask(&graph.node_visited)?.mul(&node_mask)?;

        let (local, local_logits) = self
            .local
            .forward(text, pano, &nav, &graph.mem, train, rng)?;
        let (global, global_logits) = self
            .global
            .forward(text, graph, &node_mask, &visited, train, rng)?;

        let l0 = local.hidden.narrow(1, 0, 1)?.squeeze(1)?;
        let g0 = global.hidden.narrow(1, 0, 1)?.squeeze(1)?;
        let w =
            candle_nn::ops::sigmoid(&self.decision.fuse.forward(&Tensor::cat(&[&g0, &l0], 1)?)?)?
                .unsqueeze(1)?; // [B, 1]
        let local_nodes =
            Decision::local_on_nodes(&local_logits.narrow(1, 1, v)?, &view_to_node, &nav, n)?;
        let local_fused = Tensor::cat(&[&local_logits.narrow(1, 0, 1)?, &local_nodes], 1)?;
        let one_minus_w = (w.ones_like()? - &w)?;
        let fused =
            (global_logits.broadcast_mul(&w)? + local_fused.broadcast_mul(&one_minus_w)?)?;
        let selectable = node_mask.mul(&(visited.ones_like()? - &visited)?)?;
        let mask = Tensor::cat(&[&ones_mask(b, 1, fused.device())?, &selectable], 1)?;
        let logits = mask.where_cond(
            &fused,
            &Tensor::full(MASKED_LOGIT, (b, n + 1), fused.device())?,
        )?;

        // The [MEM] states of both encoders, averaged: what this step remembers for the next.
        let mem_l = local.hidden.narrow(1, 1, 1)?.squeeze(1)?;
        let mem_g = global.hidden.narrow(1, 1, 1)?.squeeze(1)?;
        let new_mem = ((mem_l + mem_g)? * 0.5)?;

        let knowledge = MetaKnowledge {
            text: text.knowledge(),
            visual: AbilityKnowledge {
                hidden: pano.embeds.clone(),
                pooled: Some(pano.pooled.clone()),
                attn: pano.attn.clone(),
                cross_attn: None,
                mask: pano.mask.clone(),
            },
            local: local.knowledge(),
            global: global.knowledge(),
            decision: DecisionKnowledge {
                logits: logits.clone(),
                mask: mask.clone(),
                fuse_weight: w,
            },
        };
        Ok(StepOutput {
            logits,
            mask,
            new_mem,
            knowledge,
        })
    }
}

/// Word↔view matching scores `[S, B]` from pre-softmax cross-attention scores
/// `[heads, S, B, L]`: a soft maximum (log-sum-exp) over each instruction's words, averaged over
/// heads. High when some word of instruction b draws view s's attention.
fn match_scores(scores: &Tensor) -> Result<Tensor> {
    let m = scores.max_keepdim(3)?.detach();
    let lse = (scores.broadcast_sub(&m)?.exp()?.sum_keepdim(3)?.log()? + m)?.squeeze(3)?;
    lse.mean(0)
}

/// The cross-modal encoders' first cross-attention, scored for grounding pre-training.
#[derive(Debug, Clone)]
pub struct GroundingScores {
    /// Local encoder: each navigable view against each instruction `[S, B]`.
    pub local: Tensor,
    /// Global encoder: each view's frontier node against each instruction `[S, B]`.
    pub global: Tensor,
}

impl Agent {
    /// How strongly each of S views, as a navigable view of the local encoder and as the
    /// frontier node it shows in the global encoder, attends to some word of each of B
    /// instructions. Grounding pre-training (see `train::grounding`) raises the score of a view
    /// of the path against its own instruction above the others, which trains the queries and
    /// keys the decision later reads through.
    ///
    /// `views [S, hidden]`: the views' panorama embeddings ([`PanoEncoding::embeds`] rows);
    /// `angles [S, angle_dim]`: their angles relative to the agent's heading; `steps [S]` u32:
    /// the step at which each was seen.
    pub fn grounding_scores(
        &self,
        text: &TextEncoding,
        views: &Tensor,
        angles: &Tensor,
        steps: &Tensor,
    ) -> Result<GroundingScores> {
        let (s, h) = views.dims2()?;
        check_dims("grounding angles", angles, &[s, self.cfg.angle_dim])?;
        check_dims("grounding steps", steps, &[s])?;
        let text_bias =
            (text.mask.to_dtype(DType::F32)? - 1.0)?.affine(-super::layers::MASK_BIAS, 0.0)?;
        let local_tokens = self.local.norm.forward(
            &(self.local.view.forward(views)? + self.local.ang.forward(angles)?)?
                .broadcast_add(&self.local.types.row(1)?.reshape((1, h))?)?,
        )?;
        let steps = steps
            .to_dtype(DType::U32)?
            .minimum((self.global.steps.rows() - 1) as u32)?;
        let global_tokens = self.global.norm.forward(
            &(self.global.node.forward(views)? + self.global.steps.forward(&steps)?)?
                .broadcast_add(&self.global.types.row(0)?.reshape((1, h))?)?,
        )?;
        let local = self.local.layers[0].cross().all_pair_scores(
            &local_tokens,
            &text.hidden,
            &text_bias,
        )?;
        let global = self.global.layers[0].cross().all_pair_scores(
            &global_tokens,
            &text.hidden,
            &text_bias,
        )?;
        Ok(GroundingScores {
            local: match_scores(&local)?,
            global: match_scores(&global)?,
        })
    }
}

#[cfg(test)]
pub(crate) fn match_scores_for_tests(scores: &Tensor) -> Tensor {
    match_scores(scores).unwrap()
}

#[cfg(test)]
pub(crate) fn local_on_nodes_for_tests(
    logits: &Tensor,
    view_to_node: &Tensor,
    nav: &Tensor,
    n: usize,
) -> Tensor {
    Decision::local_on_nodes(logits, view_to_node, nav, n).unwrap()
}
