//! Building blocks with a backward pass on CPU and seeded randomness.
//!
//! N.B. candle 0.11's fused `LayerNorm::forward`, `ops::layer_norm` and `ops::softmax_last_dim`
//! have no backward (gradients silently stop), and its CPU dropout draws from an unseedable RNG.
//! Everything here is differentiable — LayerNorm, bias addition, the attention softmax and
//! exact GELU through icod's own fused kernels with a backward (`model::fused`), the rest composed of
//! candle primitives — and draws dropout masks from the caller's RNG.

use candle::{DType, Module, Result, Tensor, TensorId, D};
use candle_nn::{Init, VarBuilder};
use rand::RngCore;

use icod_api::agent::{Activation, AgentConfig};

pub(crate) use super::dropout::dropout;
pub(crate) use super::embedding::Embedding;
pub use super::linear::Linear;

/// Additive attention bias of a masked key. Finite, so a row whose keys are all masked (an
/// instruction replaced by padding) yields a uniform distribution instead of NaN, and large
/// enough that `exp` underflows to exactly 0 for a masked key next to a valid one.
pub(crate) const MASK_BIAS: f64 = -1e9;

// Variables are created as zeros (cheap, deterministic); `init::init_varmap` then overwrites
// every one of them from a seeded RNG. Loading a checkpoint ignores the hint.
pub(super) const ZERO: Init = Init::Const(0.0);

/// Normalises a mask of any dtype (u8, u32, i64, f32…) to u8: nonzero = 1.
pub(crate) fn as_mask(m: &Tensor) -> Result<Tensor> {
    m.ne(0f64)
}

/// An input's shape, or an error naming the input and both shapes.
pub(crate) fn check_dims(what: &str, t: &Tensor, want: &[usize]) -> Result<()> {
    if t.dims() != want {
        candle::bail!("{what}: expected shape {want:?}, got {:?}", t.dims())
    }
    Ok(())
}

/// `n` layers built by `make` under `vb`'s `encoder.layer.{i}`, as BERT names them.
pub(crate) fn encoder_layers<L>(
    n: usize,
    vb: &VarBuilder,
    make: impl Fn(VarBuilder) -> Result<L>,
) -> Result<Vec<L>> {
    (0..n)
        .map(|i| make(vb.pp("encoder").pp(format!("layer.{i}"))))
        .collect()
}

pub(crate) fn linear(inp: usize, out: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints((out, inp), "weight", ZERO)?;
    let b = if bias {
        Some(vb.get_with_hints(out, "bias", ZERO)?)
    } else {
        None
    };
    Ok(Linear::new(w, b))
}

/// LayerNorm as a composition of differentiable ops. Variables `weight`, `bias` (BERT names).
#[derive(Debug, Clone)]
pub(crate) struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub(crate) fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", ZERO)?,
            eps: eps as f32,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        super::fused::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

/// Additive attention bias `[B, 1, 1, T]` from a key mask `[B, T]` (nonzero = attend).
pub(crate) fn key_bias(mask: &Tensor) -> Result<Tensor> {
    let m = mask.to_dtype(DType::F32)?;
    ((m - 1.0)? * -MASK_BIAS)?.unsqueeze(1)?.unsqueeze(1)
}

/// One layer's keys and values `[B, heads, S, head_dim]`. The cross-attention's come from the
/// instruction, which does not change during an episode: projected once, they serve every
/// decision (see [`super::text::TextEncoding`]).
#[derive(Debug, Clone)]
pub(crate) struct KeyValues {
    pub keys: Tensor,
    pub values: Tensor,
}

impl KeyValues {
    /// The batch elements `rows` (u32/i64 indices) of both.
    pub(crate) fn select_rows(&self, rows: &Tensor) -> Result<Self> {
        Ok(Self {
            keys: self.keys.index_select(rows, 0)?,
            values: self.values.index_select(rows, 0)?,
        })
    }
}

/// Multi-head attention with residual and LayerNorm (BERT's `BertAttention`, post-LN), the
/// queries from `x`, keys and values from `kv` (self-attention when `kv` is `x`).
///
/// The key projection has no bias: it adds q·b to every key's score alike, which softmax
/// cancels, so it could never learn. Variables: `self.{query,key,value}`, `output.dense`,
/// `output.LayerNorm`.
#[derive(Debug, Clone)]
pub(crate) struct Attention {
    query: Linear,
    key: Linear,
    value: Linear,
    out: Linear,
    norm: LayerNorm,
    heads: usize,
    head_dim: usize,
    attn_dropout: f32,
    dropout: f32,
}

impl Attention {
    pub(crate) fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        let h = cfg.hidden;
        let s = vb.pp("self");
        Ok(Self {
            query: linear(h, h, true, s.pp("query"))?,
            key: linear(h, h, false, s.pp("key"))?,
            value: linear(h, h, true, s.pp("value"))?,
            out: linear(h, h, true, vb.pp("output").pp("dense"))?,
            norm: LayerNorm::new(h, cfg.layer_norm_eps, vb.pp("output").pp("LayerNorm"))?,
            heads: cfg.heads,
            head_dim: cfg.head_dim(),
            attn_dropout: cfg.attn_dropout,
            dropout: cfg.dropout,
        })
    }

    fn split(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        x.reshape((b, t, self.heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// The keys and values of `kv [B,S,H]`, split into heads.
    pub(crate) fn keys_values(&self, kv: &Tensor) -> Result<KeyValues> {
        Ok(KeyValues {
            keys: self.split(&self.key.forward(kv)?)?,
            values: self.split(&self.value.forward(kv)?)?,
        })
    }

    /// Identifies this layer's key projection: keys cached for one layer are never handed to
    /// another (of the same agent or of a teacher).
    pub(crate) fn key_weight_id(&self) -> TensorId {
        self.key.weight().id()
    }

    /// `x [B,T,H]`, `kv [B,S,H]`, `bias` broadcastable to `[B,heads,T,S]` (key mask and, for
    /// the global map, the distance bias). Returns the new states `[B,T,H]` and the attention
    /// probabilities `[B,heads,T,S]` (before dropout).
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        kv: &Tensor,
        bias: &Tensor,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<(Tensor, Tensor)> {
        self.attend(x, &self.keys_values(kv)?, bias, train, rng)
    }

    /// [`Self::forward`] with the keys and values already projected.
    pub(crate) fn attend(
        &self,
        x: &Tensor,
        kv: &KeyValues,
        bias: &Tensor,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<(Tensor, Tensor)> {
        let (b, t, h) = x.dims3()?;
        let q = self.split(&self.query.forward(x)?)?;
        let (k, v) = (&kv.keys, &kv.values);
        let scores = q.matmul(&k.t()?)?;
        let probs = super::attention_softmax::attention_softmax(
            &scores,
            (self.head_dim as f64).sqrt(),
            bias,
        )?;
        let ctx = dropout(&probs, self.attn_dropout, train, rng)?
            .matmul(v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, t, h))?;
        let out = dropout(&self.out.forward(&ctx)?, self.dropout, train, rng)?;
        Ok((self.norm.forward(&(out + x)?)?, probs))
    }

    /// Scaled pre-softmax scores of every query against every batch element's keys, with no
    /// residual, value or dropout: `x [S, H]` queries, `kv [B, L, H]`, `bias [B, L]` additive
    /// key mask → `[heads, S, B, L]`. Grounding pre-training trains these directly.
    pub(crate) fn all_pair_scores(&self, x: &Tensor, kv: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (s, _) = x.dims2()?;
        let (b, l, _) = kv.dims3()?;
        let q = self
            .query
            .forward(x)?
            .reshape((s, self.heads, self.head_dim))?
            .transpose(0, 1)?
            .contiguous()?; // [heads, S, d]
        let k = self
            .key
            .forward(kv)?
            .reshape((b * l, self.heads, self.head_dim))?
            .transpose(0, 1)?
            .contiguous()?; // [heads, B·L, d]
        let scores = (q.matmul(&k.t()?)? / (self.head_dim as f64).sqrt())?;
        scores
            .reshape((self.heads, s, b, l))?
            .broadcast_add(&bias.unsqueeze(0)?.unsqueeze(0)?)
    }
}

/// Position-wise feed-forward with residual and LayerNorm. Variables `intermediate.dense`,
/// `output.dense`, `output.LayerNorm`.
#[derive(Debug, Clone)]
pub(crate) struct FeedForward {
    up: Linear,
    down: Linear,
    norm: LayerNorm,
    activation: Activation,
    dropout: f32,
}

impl FeedForward {
    pub(crate) fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        Ok(Self {
            up: linear(
                cfg.hidden,
                cfg.intermediate,
                true,
                vb.pp("intermediate").pp("dense"),
            )?,
            down: linear(
                cfg.intermediate,
                cfg.hidden,
                true,
                vb.pp("output").pp("dense"),
            )?,
            norm: LayerNorm::new(
                cfg.hidden,
                cfg.layer_norm_eps,
                vb.pp("output").pp("LayerNorm"),
            )?,
            activation: cfg.activation,
            dropout: cfg.dropout,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor, train: bool, rng: &mut dyn RngCore) -> Result<Tensor> {
        let u = self.up.forward(x)?;
        let u = match self.activation {
            Activation::Gelu => super::fused::gelu_erf(&u)?,
            Activation::Relu => u.relu()?,
        };
        let out = dropout(&self.down.forward(&u)?, self.dropout, train, rng)?;
        self.norm.forward(&(out + x)?)
    }
}

/// A transformer encoder layer (BERT's `BertLayer`): self-attention, then feed-forward.
#[derive(Debug, Clone)]
pub(crate) struct SelfLayer {
    attention: Attention,
    ffn: FeedForward,
}

impl SelfLayer {
    pub(crate) fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        Ok(Self {
            attention: Attention::new(vb.pp("attention"), cfg)?,
            ffn: FeedForward::new(vb, cfg)?,
        })
    }

    pub(crate) fn forward(
        &self,
        x: &Tensor,
        bias: &Tensor,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<(Tensor, Tensor)> {
        let (x, probs) = self.attention.forward(x, x, bias, train, rng)?;
        Ok((self.ffn.forward(&x, train, rng)?, probs))
    }
}

/// A stack of self-attention layers over `x` with one key `bias` (the text and the panorama
/// encoders). Returns the last states and the last layer's attention, the module's
/// meta-knowledge; `what` names the stack in the error for an empty one.
pub(crate) fn run_self_layers(
    layers: &[SelfLayer],
    mut x: Tensor,
    bias: &Tensor,
    train: bool,
    rng: &mut dyn RngCore,
    what: &str,
) -> Result<(Tensor, Tensor)> {
    let mut attn = None;
    for layer in layers {
        let (y, p) = layer.forward(&x, bias, train, rng)?;
        x = y;
        attn = Some(p);
    }
    match attn {
        Some(attn) => Ok((x, attn)),
        None => candle::bail!("{what}: no layers (the config asks for at least one)"),
    }
}

/// A cross-modal layer as DUET's `GraphLXRTXLayer`: cross-attention to the instruction
/// (Sec. 3.2, χ_co-attn: visual tokens as Q, F_I as K and V), then self-attention among the
/// visual tokens (with the graph's distance bias in the global encoder), then feed-forward.
/// Variables `cross_attention.*`, `attention.*`, `intermediate.dense`, `output.*`.
#[derive(Debug, Clone)]
pub(crate) struct CrossLayer {
    cross: Attention,
    attention: Attention,
    ffn: FeedForward,
}

/// The outputs of a cross-modal layer: states and both attention maps.
pub(crate) struct CrossOut {
    pub hidden: Tensor,
    pub self_attn: Tensor,
    pub cross_attn: Tensor,
}

impl CrossLayer {
    pub(crate) fn new(vb: VarBuilder, cfg: &AgentConfig) -> Result<Self> {
        Ok(Self {
            cross: Attention::new(vb.pp("cross_attention"), cfg)?,
            attention: Attention::new(vb.pp("attention"), cfg)?,
            ffn: FeedForward::new(vb, cfg)?,
        })
    }

    /// The cross-attention to the instruction.
    pub(crate) fn cross(&self) -> &Attention {
        &self.cross
    }

    /// `text`: the instruction's keys and values for this layer's cross-attention
    /// (`self.cross().keys_values(F_I)`).
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        text: &KeyValues,
        text_bias: &Tensor,
        self_bias: &Tensor,
        train: bool,
        rng: &mut dyn RngCore,
    ) -> Result<CrossOut> {
        let (x, cross_attn) = self.cross.attend(x, text, text_bias, train, rng)?;
        let (x, self_attn) = self.attention.forward(&x, &x, self_bias, train, rng)?;
        Ok(CrossOut {
            hidden: self.ffn.forward(&x, train, rng)?,
            self_attn,
            cross_attn,
        })
    }
}

/// The prediction head H(·) of Sec. 3.2: dense → ReLU → LayerNorm → dense to one logit.
/// Variables `dense`, `LayerNorm`, `out`.
#[derive(Debug, Clone)]
pub(crate) struct PredictionHead {
    dense: Linear,
    norm: LayerNorm,
    out: Linear,
}

impl PredictionHead {
    /// `out_bias`: whether the final logit has a bias. Leave it off where every candidate would
    /// get the same shift (softmax cancels it, so it would never learn).
    pub(crate) fn new(dim: usize, out_bias: bool, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            dense: linear(dim, dim, true, vb.pp("dense"))?,
            norm: LayerNorm::new(dim, eps, vb.pp("LayerNorm"))?,
            out: linear(dim, 1, out_bias, vb.pp("out"))?,
        })
    }

    /// `[.., dim]` → `[..]`.
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.norm.forward(&self.dense.forward(x)?.relu()?)?;
        self.out.forward(&y)?.squeeze(D::Minus1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::Device;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn all_pair_scores_are_the_attention_logits_of_every_pair() {
        // Independent definition: the softmax over one instruction's words of the pair scores
        // of view s is the attention that view would get from `forward` on that instruction.
        let cfg = AgentConfig::preset("tiny-l").unwrap();
        let dev = Device::Cpu;
        let varmap = candle_nn::VarMap::new();
        let attn =
            Attention::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), &cfg).unwrap();
        super::super::init::init_varmap(&varmap, &cfg, 5).unwrap();
        let (s, b, l) = (3, 2, 5);
        let x = Tensor::randn(0f32, 1.0, (s, cfg.hidden), &dev).unwrap();
        let kv = Tensor::randn(0f32, 1.0, (b, l, cfg.hidden), &dev).unwrap();
        let mask = Tensor::new(&[[1u8, 1, 1, 1, 1], [1, 1, 1, 0, 0]], &dev).unwrap();
        let bias = key_bias(&mask)
            .unwrap()
            .squeeze(1)
            .unwrap()
            .squeeze(1)
            .unwrap();
        let pairs = attn.all_pair_scores(&x, &kv, &bias).unwrap();
        assert_eq!(pairs.dims(), &[cfg.heads, s, b, l]);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for bi in 0..b {
            let kv_b = kv.narrow(0, bi, 1).unwrap();
            let bias_b = key_bias(&mask.narrow(0, bi, 1).unwrap()).unwrap();
            let (_, probs) = attn
                .forward(&x.unsqueeze(0).unwrap(), &kv_b, &bias_b, false, &mut rng)
                .unwrap(); // [1, heads, S, L]
            let want = probs.squeeze(0).unwrap();
            let got = candle_nn::ops::softmax(
                &pairs.narrow(2, bi, 1).unwrap().squeeze(2).unwrap(),
                D::Minus1,
            )
            .unwrap();
            let diff = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(diff < 1e-6, "instruction {bi}: {diff}");
        }
    }

    #[test]
    fn fully_masked_attention_rows_stay_finite() {
        let cfg = AgentConfig::preset("tiny-m").unwrap();
        let varmap = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let attn = Attention::new(vb, &cfg).unwrap();
        super::super::init::init_varmap(&varmap, &cfg, 1).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, cfg.hidden), &Device::Cpu).unwrap();
        let mask = Tensor::new(&[[0u8, 0, 0], [1, 0, 1]], &Device::Cpu).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (y, probs) = attn
            .forward(&x, &x, &key_bias(&mask).unwrap(), false, &mut rng)
            .unwrap();
        let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(y.iter().all(|v| v.is_finite()));
        // Second example: key 1 is masked next to valid keys, so its probability is exactly 0.
        let masked = probs.narrow(0, 1, 1).unwrap().narrow(3, 1, 1).unwrap();
        assert_eq!(
            masked
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            0.0
        );
        // First example: all keys masked, uniform rows.
        let row = probs
            .narrow(0, 0, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(row.iter().all(|&v| (v - 1.0 / 3.0).abs() < 1e-3), "{row:?}");
    }
}
