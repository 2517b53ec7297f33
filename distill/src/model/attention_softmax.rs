//! Attention's scores to probabilities in one op: scale, add the bias (key mask, distance
//! bias), softmax over the keys (issue 15).
//!
//! Why: composed, `softmax(q·kᵀ / √d + bias)` makes two full `[B, heads, T, S]` tensors
//! before the softmax (the scaled scores and the biased ones), and autograd keeps both alive
//! until the backward pass. In S1's grounding phase, where 64 instructions are encoded at once,
//! those two were a third of the text encoder's activations. Fused, the graph keeps only the
//! raw scores (the matmul's output) and the probabilities, and the forward makes one pass.
//!
//! The arithmetic is the composed ops', in their order — `scores · (1/√d) + bias`, then the
//! softmax kernel of [`super::fused::softmax_last_dim`] — so the result is the same bit for bit
//! (tested), and so is the backward: `d_pre = y·(dy − Σ dy·y)`, `d_scores = d_pre · (1/√d)`,
//! `d_bias = d_pre` when the bias is learned (the global encoder's distance bias).

use candle::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};

use super::fused::{kernels, rows_of, slice, softmax_rows_fast, Kernels, SoftmaxBackward};

/// `softmax(scores / divisor + bias)` over the last dimension. `scores [.., S]`; `bias`
/// broadcastable to `scores` (it is read through its strides, never materialised).
pub fn attention_softmax(scores: &Tensor, divisor: f64, bias: &Tensor) -> Result<Tensor> {
    if scores.dtype() != DType::F32 || bias.dtype() != DType::F32 || kernels() == Kernels::Candle {
        return super::fused::softmax_last_dim(&(scores / divisor)?.broadcast_add(bias)?);
    }
    let bias = bias.broadcast_as(scores.shape())?;
    scores.contiguous()?.apply_op2(
        &bias,
        ScaledBiasedSoftmax {
            // As candle's `Tensor / f64` does: an affine map by the reciprocal, in f32.
            scale: (1.0 / divisor) as f32,
        },
    )
}

/// Rows of scores turned into probabilities per call of the softmax kernel: enough to amortise
/// the call, few enough that the scratch stays in the first-level cache.
const SCRATCH_ELEMS: usize = 4096;

struct ScaledBiasedSoftmax {
    scale: f32,
}

impl CustomOp2 for ScaledBiasedSoftmax {
    fn name(&self) -> &'static str {
        "icod-attention-softmax"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let CpuStorage::F32(bias) = s2 else {
            candle::bail!("{}: f32 bias only", self.name());
        };
        if l2.shape() != l1.shape() {
            candle::bail!("{}: bias not broadcast to the scores' shape", self.name());
        }
        let (rows, h) = rows_of(l1.shape())?;
        let dims = l1.shape().dims();
        let strides = l2.stride();
        let last_stride = strides[dims.len() - 1];
        // The offset of each row's first bias entry, from the row's index in every leading
        // dimension (broadcast dimensions have stride 0).
        let row_offset = |mut r: usize| {
            let mut off = l2.start_offset();
            for d in (0..dims.len() - 1).rev() {
                off += (r % dims[d]) * strides[d];
                r /= dims[d];
            }
            off
        };
        let mut out = Vec::with_capacity(x.len());
        let per_chunk = (SCRATCH_ELEMS / h).max(1);
        let mut scratch = vec![0f32; per_chunk * h];
        for first in (0..rows).step_by(per_chunk) {
            let n = per_chunk.min(rows - first);
            for i in 0..n {
                let row = first + i;
                let (src, pre) = (&x[row * h..][..h], &mut scratch[i * h..][..h]);
                let off = row_offset(row);
                if last_stride == 1 {
                    for ((p, v), b) in pre.iter_mut().zip(src).zip(&bias[off..off + h]) {
                        *p = v * self.scale + b;
                    }
                } else {
                    for (j, (p, v)) in pre.iter_mut().zip(src).enumerate() {
                        *p = v * self.scale + bias[off + j * last_stride];
                    }
                }
            }
            softmax_rows_fast(&scratch[..n * h], &mut out, h);
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _scores: &Tensor,
        bias: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let d_pre = y.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxBackward)?;
        let d_scores = d_pre.affine(self.scale as f64, 0.0)?;
        let d_bias = bias.track_op().then_some(d_pre);
        Ok((Some(d_scores), d_bias))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_support::{weighted_sum, worst_and_scale};
    use candle::{Device, Var};

    fn var(shape: &[usize], seed: u64) -> Var {
        let n: usize = shape.iter().product();
        let vals: Vec<f32> = (0..n)
            .map(|i| (((i as u64 * 2654435761 + seed * 97) % 1000) as f32 / 125.0) - 4.0)
            .collect();
        Var::from_tensor(&Tensor::from_vec(vals, shape, &Device::Cpu).unwrap()).unwrap()
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    /// softmax(scores / √d + bias) in one op and in three (candle's scaling and bias, then the
    /// softmax kernel): the same bits in values, the same gradients for `vars` (to float
    /// reordering in the broadcast reductions), none of them zero.
    fn assert_same_as_composed(scores: &Var, bias: &Tensor, vars: &[&Var]) {
        let divisor = 4f64.sqrt() * 2.0;
        let fused = attention_softmax(scores.as_tensor(), divisor, bias).unwrap();
        // What the layers computed before: the scaling and the bias as candle ops, then the
        // softmax kernel.
        let composed = crate::model::fused::softmax_last_dim(
            &(scores.as_tensor() / divisor)
                .unwrap()
                .broadcast_add(bias)
                .unwrap(),
        )
        .unwrap();
        assert_eq!(values(&fused), values(&composed));
        let (gf, gc) = (
            weighted_sum(&fused).backward().unwrap(),
            weighted_sum(&composed).backward().unwrap(),
        );
        for (i, v) in vars.iter().enumerate() {
            let (f, c) = (values(gf.get(v).unwrap()), values(gc.get(v).unwrap()));
            let (worst, scale) = worst_and_scale(&f, &c);
            assert!(
                worst <= 1e-6 * scale,
                "var {i}: gradients differ by {worst}"
            );
            assert!(scale > 0.0, "var {i}: no gradient");
        }
    }

    #[test]
    fn a_key_mask_broadcast_over_heads_and_queries_matches_the_composed_ops() {
        let scores = var(&[2, 3, 5, 9], 1);
        // Batch element 1 masks its last two keys as `key_bias` does (−1e4 added).
        let mask: Vec<f32> = (0..18).map(|i| if i >= 16 { -1e4 } else { 0.0 }).collect();
        let bias = Tensor::from_vec(mask, (2, 1, 1, 9), &Device::Cpu).unwrap();
        assert_same_as_composed(&scores, &bias, &[&scores]);
        let probs = attention_softmax(scores.as_tensor(), 4.0, &bias).unwrap();
        let masked = values(&probs.narrow(0, 1, 1).unwrap().narrow(3, 7, 2).unwrap());
        assert!(masked.iter().all(|p| *p == 0.0), "{masked:?}");
    }

    #[test]
    fn a_learned_bias_gets_the_composed_gradient() {
        // The global encoder's case: a distance bias per head and query, itself trained.
        let scores = var(&[2, 2, 4, 6], 2);
        let bias = var(&[2, 2, 4, 6], 3);
        assert_same_as_composed(&scores, bias.as_tensor(), &[&scores, &bias]);
        // And broadcast from fewer dimensions, reduced back by candle's broadcast backward.
        let per_key = var(&[6], 4);
        assert_same_as_composed(&scores, per_key.as_tensor(), &[&scores, &per_key]);
    }

    #[test]
    fn rows_longer_than_the_scratch_and_a_partial_last_chunk_are_covered() {
        // 3 rows of 3000 keys: one row per chunk. 700 rows of 7: a last chunk of 700 % 585.
        for shape in [[1, 1, 3, 3000], [1, 2, 350, 7]] {
            let scores = var(&shape, 5);
            let bias = Tensor::zeros(shape[3], DType::F32, &Device::Cpu).unwrap();
            assert_same_as_composed(&scores, &bias, &[&scores]);
        }
    }
}
