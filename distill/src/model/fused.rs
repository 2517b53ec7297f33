//! Fused CPU kernels with their own backward, as candle custom ops (issue 15).
//!
//! Why: composed of candle primitives, a bias or a LayerNorm scale broadcast from `[H]` to
//! `[B, T, H]` back-propagates through `sum_keepdim` over the leading dimensions, which candle's
//! CPU backend runs in its generic strided loop; in a tiny-l training step that was a quarter of
//! the time. Here the forward passes walk contiguous rows and the parameter gradients are
//! column sums over those rows, written as plain loops the compiler vectorises.
//!
//! Every op works on f32 tensors on the CPU (the only ones icod trains) and makes its inputs
//! contiguous first. The backward passes are themselves ops without backward: icod never
//! differentiates twice.

use candle::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};

/// The f32 slice a contiguous layout covers.
fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle::bail!("{what}: f32 only");
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => candle::bail!("{what}: needs a contiguous tensor"),
    }
}

/// The size of the last dimension, and how many rows of it there are.
fn rows_of(shape: &Shape) -> Result<(usize, usize)> {
    let h = *shape.dims().last().unwrap_or(&1);
    if h == 0 {
        candle::bail!("an empty last dimension");
    }
    Ok((shape.elem_count() / h, h))
}

/// `x [.., H] + b [H]`.
pub fn bias_add(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 {
        return x.broadcast_add(b);
    }
    x.contiguous()?.apply_op2(&b.contiguous()?, BiasAdd)
}

/// `x [.., H] · w [H] + b [H]` after normalising each row of `x` to zero mean and unit
/// variance (biased, with `eps`): LayerNorm, as `candle_nn::ops::layer_norm_slow` computes it.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    if x.dtype() != DType::F32 {
        return candle_nn::ops::layer_norm_slow(x, w, b, eps);
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, LayerNormOp { eps })
}

struct BiasAdd;

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "icod-bias-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let b = slice(s2, l2, self.name())?;
        let (_, h) = rows_of(l1.shape())?;
        if b.len() != h {
            candle::bail!("{}: bias of {} for rows of {h}", self.name(), b.len());
        }
        let mut out = Vec::with_capacity(x.len());
        for row in x.chunks_exact(h) {
            out.extend(row.iter().zip(b).map(|(x, b)| x + b));
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let db = grad.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(grad), Some(db)))
    }
}

/// `[.., H] → [H]`: the sum over every row.
struct ColumnSum;

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "icod-column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let (_, h) = rows_of(l.shape())?;
        let mut acc = vec![0f32; h];
        for row in x.chunks_exact(h) {
            for (a, v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
        Ok((CpuStorage::F32(acc), Shape::from(h)))
    }
}

struct LayerNormOp {
    eps: f32,
}

/// Mean and 1/sqrt(var + eps) of one row (two passes, as the composed version).
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "icod-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let w = slice(s2, l2, self.name())?;
        let b = slice(s3, l3, self.name())?;
        let (_, h) = rows_of(l1.shape())?;
        if w.len() != h || b.len() != h {
            candle::bail!("{}: weight and bias must have {h} entries", self.name());
        }
        let mut out = Vec::with_capacity(x.len());
        for row in x.chunks_exact(h) {
            let (mean, rstd) = moments(row, self.eps);
            out.extend(
                row.iter()
                    .zip(w.iter().zip(b))
                    .map(|(v, (w, b))| (v - mean) * rstd * w + b),
            );
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let all = x.apply_op3_no_bwd(w, &grad, &LayerNormBackward { eps: self.eps })?;
        let n = x.elem_count();
        let h = w.elem_count();
        let dx = all.narrow(0, 0, n)?.reshape(x.shape())?;
        let dw = all.narrow(0, n, h)?;
        let db = all.narrow(0, n + h, h)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// LayerNorm's gradients from `(x, w, dy)` in one pass over the rows, laid end to end:
/// `dx` (x's shape, flattened), then `dw [H]`, then `db [H]`.
///
/// With x̂ = (x − μ)·r and g = dy·w per row of H: dx = r·(g − mean(g) − x̂·mean(g·x̂)),
/// dw = Σ_rows dy·x̂, db = Σ_rows dy.
struct LayerNormBackward {
    eps: f32,
}

impl CustomOp3 for LayerNormBackward {
    fn name(&self) -> &'static str {
        "icod-layer-norm-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let w = slice(s2, l2, self.name())?;
        let dy = slice(s3, l3, self.name())?;
        let (_, h) = rows_of(l1.shape())?;
        let n = x.len();
        let mut out = vec![0f32; n + 2 * h];
        let (dx, params) = out.split_at_mut(n);
        let (dw, db) = params.split_at_mut(h);
        let mut xhat = vec![0f32; h];
        let mut g = vec![0f32; h];
        for ((row, dyr), dxr) in x
            .chunks_exact(h)
            .zip(dy.chunks_exact(h))
            .zip(dx.chunks_exact_mut(h))
        {
            let (mean, rstd) = moments(row, self.eps);
            let (mut sum_g, mut sum_gx) = (0f32, 0f32);
            for j in 0..h {
                xhat[j] = (row[j] - mean) * rstd;
                g[j] = dyr[j] * w[j];
                sum_g += g[j];
                sum_gx += g[j] * xhat[j];
                dw[j] += dyr[j] * xhat[j];
                db[j] += dyr[j];
            }
            let (mean_g, mean_gx) = (sum_g / h as f32, sum_gx / h as f32);
            for j in 0..h {
                dxr[j] = rstd * (g[j] - mean_g - xhat[j] * mean_gx);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(n + 2 * h)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{Device, Var};

    /// max |a − b| / max |b|: the difference relative to the tensor's scale (entries near 0
    /// differ by float reordering alone).
    fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(f32::MIN_POSITIVE);
        a.iter()
            .zip(&b)
            .map(|(a, b)| (a - b).abs() / scale)
            .fold(0f32, f32::max)
    }

    fn var(shape: &[usize], seed: u64) -> Var {
        let dev = Device::Cpu;
        let n: usize = shape.iter().product();
        let vals: Vec<f32> = (0..n)
            .map(|i| (((i as u64 * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0)
            .collect();
        Var::from_tensor(&Tensor::from_vec(vals, shape, &dev).unwrap()).unwrap()
    }

    /// A loss that weighs every output differently, so every gradient entry differs.
    fn weighted_sum(y: &Tensor) -> Tensor {
        let n = y.elem_count();
        let w: Vec<f32> = (0..n).map(|i| 0.5 + (i % 7) as f32 * 0.25).collect();
        let w = Tensor::from_vec(w, y.shape(), y.device()).unwrap();
        (y * w).unwrap().sum_all().unwrap()
    }

    #[test]
    fn bias_add_matches_broadcast_add_in_values_and_gradients() {
        let x = var(&[3, 5, 7], 1);
        let b = var(&[7], 2);
        let fused = bias_add(x.as_tensor(), b.as_tensor()).unwrap();
        let composed = x.as_tensor().broadcast_add(b.as_tensor()).unwrap();
        assert!(rel_diff(&fused, &composed) < 1e-6);
        let gf = weighted_sum(&fused).backward().unwrap();
        let gc = weighted_sum(&composed).backward().unwrap();
        for v in [&x, &b] {
            let (f, c) = (gf.get(v).unwrap(), gc.get(v).unwrap());
            assert!(rel_diff(f, c) < 1e-5, "{}", rel_diff(f, c));
            assert!(f.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        }
    }

    #[test]
    fn layer_norm_matches_the_composed_one_in_values_and_gradients() {
        for shape in [[2, 3, 16], [1, 4, 5]] {
            let h = shape[2];
            let x = var(&shape, 3);
            let w = var(&[h], 4);
            let b = var(&[h], 5);
            let (xt, wt, bt) = (x.as_tensor(), w.as_tensor(), b.as_tensor());
            let fused = layer_norm(xt, wt, bt, 1e-12).unwrap();
            let composed = candle_nn::ops::layer_norm_slow(xt, wt, bt, 1e-12).unwrap();
            assert!(rel_diff(&fused, &composed) < 1e-5, "{}", rel_diff(&fused, &composed));
            let gf = weighted_sum(&fused).backward().unwrap();
            let gc = weighted_sum(&composed).backward().unwrap();
            for v in [&x, &w, &b] {
                let (f, c) = (gf.get(v).unwrap(), gc.get(v).unwrap());
                assert!(rel_diff(f, c) < 1e-5, "{shape:?}: {}", rel_diff(f, c));
                assert!(f.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
            }
        }
    }

    #[test]
    fn the_ops_take_strided_inputs() {
        let x = var(&[6, 4], 6);
        let t = x.as_tensor().t().unwrap();
        let b = var(&[6], 7);
        let fused = bias_add(&t, b.as_tensor()).unwrap();
        let composed = t.broadcast_add(b.as_tensor()).unwrap();
        assert!(rel_diff(&fused, &composed) < 1e-6);
    }
}
