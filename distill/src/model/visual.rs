//! The visual ability (Sec. 3.2, Eqs. 2–3 and 8): the panorama encoder, its input and its
//! output.

use candle::{bail, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use rand::RngCore;

use super::layers::{
    as_mask, check_dims, dropout, encoder_layers, key_bias, linear, run_self_layers, LayerNorm,
    Linear, SelfLayer,
};
use icod_api::agent::AgentConfig;

/// One panoramic observation per batch element.
#[derive(Debug, Clone)]
pub struct PanoInput {
    /// View features `[B, V, feat_dim]` f32 (R2R: V = 36, 12 headings × 3 elevations).
    pub feats: Tensor,
    /// Angle features `[B, V, angle_dim]` f32, relative to the agent's heading, e.g.
    /// (sin θ, cos θ, sin φ, cos φ).
    pub angles: Tensor,
    /// Real views `[B, V]` (nonzero = real; 0 pads a shorter panorama).
    pub mask: Tensor,
}

/// The panorama encoder's output (the visual ability).
#[derive(Debug, Clone)]
pub struct PanoEncoding {
    /// F_v, per-view embeddings `[B, V, hidden]`. The caller averages the views that see an
    /// unvisited node into that node's embedding.
    pub embeds: Tensor,
    /// GAA pooling of the views `[B, hidden]`: the current node's embedding once visited.
    pub pooled: Tensor,
    /// Last layer's self-attention `[B, heads, V, V]`.
    pub attn: Tensor,
    /// Real views `[B, V]` u8.
    pub mask: Tensor,
    /// The input angles `[B, V, angle_dim]`, reused by the local encoder.
    pub angles: Tensor,
}

/// Views + angles → `pano_layers` transformer layers → F_v, and GAA pooling (Sec. 3.2, Eqs. 2–3
/// and 8). Input embedding as DUET's `ImageEmbeddings`: LN(φ_v(V)) + LN(φ_vp(γ)) → LN.
/// Variables under `visual.`.
#[derive(Debug, Clone)]
pub(super) struct PanoEncoder {
    img: Linear,
    img_norm: LayerNorm,
    ang: Linear,
    ang_norm: LayerNorm,
    norm: LayerNorm,
    layers: Vec<SelfLayer>,
    /// GOAT's Global Adaptive Aggregation: a learned score per view, softmax over real views,
    /// weighted sum (DUET averages; the score makes the pooling learnable). No bias: it would
    /// shift every view's score alike.
    gaa: Linear,
    dropout: f32,
    feat_dropout: f32,
    feat_dim: usize,
    angle_dim: usize,
}

impl PanoEncoder {
    pub(super) fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        let (h, eps) = (cfg.hidden, cfg.layer_norm_eps);
        let e = vb.pp("embeddings");
        let layers = encoder_layers(cfg.pano_layers, &vb, |vb| SelfLayer::new(vb, cfg))?;
        Ok(Self {
            img: linear(cfg.feat_dim, h, true, e.pp("img_linear"))?,
            img_norm: LayerNorm::new(h, eps, e.pp("img_LayerNorm"))?,
            ang: linear(cfg.angle_dim, h, true, e.pp("ang_linear"))?,
            ang_norm: LayerNorm::new(h, eps, e.pp("ang_LayerNorm"))?,
            norm: LayerNorm::new(h, eps, e.pp("LayerNorm"))?,
            layers,
            gaa: linear(h, 1, false, vb.pp("gaa"))?,
            dropout: cfg.dropout,
            feat_dropout: cfg.feat_dropout,
            feat_dim: cfg.feat_dim,
            angle_dim: cfg.angle_dim,
        })
    }

    pub(super) fn forward(
        &self,
        pano: &PanoInput,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<PanoEncoding> {
        let (b, v, f) = pano.feats.dims3()?;
        if f != self.feat_dim {
            bail!(
                "view features have width {f}, the model expects feat_dim {}",
                self.feat_dim
            )
        }
        check_dims("view angles", &pano.angles, &[b, v, self.angle_dim])?;
        check_dims("view mask", &pano.mask, &[b, v])?;
        let feats = dropout(&pano.feats, self.feat_dropout, train, rng)?;
        let x = (self.img_norm.forward(&self.img.forward(&feats)?)?
            + self.ang_norm.forward(&self.ang.forward(&pano.angles)?)?)?;
        let x = dropout(&self.norm.forward(&x)?, self.dropout, train, rng)?;
        let mask = as_mask(&pano.mask)?;
        let bias = key_bias(&mask)?;
        let (x, attn) = run_self_layers(&self.layers, x, &bias, train, rng, "pano_layers")?;
        let scores = self.gaa.forward(&x)?.squeeze(D::Minus1)?;
        let scores = scores.broadcast_add(&bias.squeeze(1)?.squeeze(1)?)?;
        let weights = super::fused::softmax_last_dim(&scores)?;
        let pooled = weights.unsqueeze(1)?.matmul(&x)?.squeeze(1)?;
        Ok(PanoEncoding {
            embeds: x,
            pooled,
            attn,
            mask,
            angles: pano.angles.clone(),
        })
    }
}
