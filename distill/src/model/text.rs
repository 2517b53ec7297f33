//! The text ability (Sec. 3.2, Eq. 4): the instruction encoder, and its encoding with the
//! cross-modal layers' keys and values of it, projected once per episode.

use std::sync::{Arc, Mutex};

use candle::{bail, DType, Module, Result, Tensor, TensorId};
use candle_nn::VarBuilder;
use rand::RngCore;

use super::knowledge::AbilityKnowledge;
use super::layers::{
    as_mask, check_dims, dropout, encoder_layers, key_bias, run_self_layers, CrossLayer, Embedding,
    KeyValues, LayerNorm, SelfLayer,
};
use icod_api::agent::AgentConfig;

/// The instruction's encoding, computed once per episode by [`crate::model::Agent::encode_text`].
#[derive(Debug, Clone)]
pub struct TextEncoding {
    /// F_I, `[B, L, hidden]`.
    pub hidden: Tensor,
    /// Last layer's self-attention `[B, heads, L, L]`.
    pub attn: Tensor,
    /// Real tokens `[B, L]` u8.
    pub mask: Tensor,
    /// The cross-modal layers' keys and values of `hidden`, filled by the first decision.
    cross_keys: CrossKeyCache,
}

/// Keys and values of F_I for each cross-modal layer that has attended to it. The instruction
/// is fixed for an episode, so projecting it again at every decision (six layers, two
/// projections each) repeated the same products; at batch 1 they were most of the global
/// encoder's work. Shared by clones; an entry is used only for the same layer (its key weight)
/// and the same `hidden` tensor, so a rebuilt encoding never sees stale keys.
#[derive(Debug, Clone, Default)]
struct CrossKeyCache(Arc<Mutex<Vec<CachedKeys>>>);

#[derive(Debug, Clone)]
struct CachedKeys {
    layer: TensorId,
    hidden: TensorId,
    keys: KeyValues,
}

impl TextEncoding {
    pub fn new(hidden: Tensor, attn: Tensor, mask: Tensor) -> Self {
        Self {
            hidden,
            attn,
            mask,
            cross_keys: CrossKeyCache::default(),
        }
    }

    /// The batch elements `rows` (u32/i64 indices), keys already projected included.
    pub fn select_rows(&self, rows: &Tensor) -> Result<Self> {
        let selected = Self::new(
            self.hidden.index_select(rows, 0)?,
            self.attn.index_select(rows, 0)?,
            self.mask.index_select(rows, 0)?,
        );
        let cached = self.cross_keys.0.lock().expect("cache lock").clone();
        let mut moved = Vec::with_capacity(cached.len());
        for entry in cached.iter().filter(|e| e.hidden == self.hidden.id()) {
            moved.push(CachedKeys {
                layer: entry.layer,
                hidden: selected.hidden.id(),
                keys: entry.keys.select_rows(rows)?,
            });
        }
        *selected.cross_keys.0.lock().expect("cache lock") = moved;
        Ok(selected)
    }

    /// This layer's cross-attention keys and values of F_I, projected on first use.
    pub(super) fn keys_for(&self, layer: &CrossLayer) -> Result<KeyValues> {
        let id = layer.cross().key_weight_id();
        let mut cache = self.cross_keys.0.lock().expect("cache lock");
        let hidden = self.hidden.id();
        if let Some(hit) = cache.iter().find(|e| e.layer == id && e.hidden == hidden) {
            return Ok(hit.keys.clone());
        }
        let keys = layer.cross().keys_values(&self.hidden)?;
        cache.push(CachedKeys {
            layer: id,
            hidden,
            keys: keys.clone(),
        });
        Ok(keys)
    }

    pub fn knowledge(&self) -> AbilityKnowledge {
        AbilityKnowledge {
            hidden: self.hidden.clone(),
            pooled: None,
            attn: self.attn.clone(),
            cross_attn: None,
            mask: self.mask.clone(),
        }
    }
}

/// Word + position embeddings → LayerNorm → `text_layers` transformer layers (Sec. 3.2, Eq. 4:
/// F_I = χ_RoBERTa(φ_i(I) + φ_ip(P_I))). Variables under `text.`.
#[derive(Debug, Clone)]
pub(super) struct TextEncoder {
    words: Embedding,
    positions: Embedding,
    norm: LayerNorm,
    layers: Vec<SelfLayer>,
    dropout: f32,
}

impl TextEncoder {
    pub(super) fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        let e = vb.pp("embeddings");
        let layers = encoder_layers(cfg.text_layers, &vb, |vb| SelfLayer::new(vb, cfg))?;
        Ok(Self {
            words: Embedding::new(cfg.vocab_size, cfg.hidden, e.pp("word_embeddings"))?,
            positions: Embedding::new(cfg.max_text_len, cfg.hidden, e.pp("position_embeddings"))?,
            norm: LayerNorm::new(cfg.hidden, cfg.layer_norm_eps, e.pp("LayerNorm"))?,
            layers,
            dropout: cfg.dropout,
        })
    }

    pub(super) fn forward(
        &self,
        tokens: &Tensor,
        mask: &Tensor,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<TextEncoding> {
        let (b, l) = tokens.dims2()?;
        check_dims("text mask", mask, &[b, l])?;
        if l == 0 || l > self.positions.rows() {
            bail!(
                "instruction length {l} is not in 1..={} (max_text_len)",
                self.positions.rows()
            )
        }
        let tokens = tokens.to_dtype(DType::U32)?;
        let top = tokens.flatten_all()?.max(0)?.to_scalar::<u32>()? as usize;
        if top >= self.words.rows() {
            bail!(
                "token id {top} is outside the vocabulary (vocab_size {})",
                self.words.rows()
            )
        }
        let pos = Tensor::arange(0u32, l as u32, tokens.device())?;
        let x = self
            .words
            .forward(&tokens)?
            .broadcast_add(&self.positions.forward(&pos)?.unsqueeze(0)?)?;
        let x = dropout(&self.norm.forward(&x)?, self.dropout, train, rng)?;
        let mask = as_mask(mask)?;
        let bias = key_bias(&mask)?;
        let (x, attn) = run_self_layers(&self.layers, x, &bias, train, rng, "text_layers")?;
        Ok(TextEncoding::new(x, attn, mask))
    }
}
