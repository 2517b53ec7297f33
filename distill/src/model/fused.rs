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

use std::cell::Cell;

use candle::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};

use super::vector_math::{
    dot, erf_lanes, exp_lanes, max, padded, push, sum, sum_by, with_avx2, BLOCK,
};

with_avx2!(pub(super) fn softmax_rows_fast(x: &[f32], out: &mut Vec<f32>, h: usize) = softmax_rows);
with_avx2!(fn gelu_fast(x: &[f32], out: &mut Vec<f32>) = gelu);
with_avx2!(fn gelu_backward_fast(x: &[f32], y: &[f32], dy: &[f32], out: &mut Vec<f32>) = gelu_backward);

/// Which implementation the layers use for the ops that have a fused kernel here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernels {
    /// icod's fused kernels (the default).
    #[default]
    Fused,
    /// The same ops composed of candle primitives, as icod computed them before the fused
    /// kernels: for `icod bench step --kernels` (before and after in one run) and for the
    /// tests that check the two agree on a whole training step.
    Candle,
}

thread_local! {
    static KERNELS: Cell<Kernels> = const { Cell::new(Kernels::Fused) };
}

/// The kernels this thread's layers use. Per thread, so a test (or a benchmark) that picks
/// candle's ops cannot change what a training running beside it computes.
pub fn kernels() -> Kernels {
    KERNELS.with(Cell::get)
}

/// Runs `f` with this thread's layers on `k`, then restores the previous choice.
pub fn with_kernels<T>(k: Kernels, f: impl FnOnce() -> T) -> T {
    struct Restore(Kernels);
    impl Drop for Restore {
        fn drop(&mut self) {
            KERNELS.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(KERNELS.with(|c| c.replace(k)));
    f()
}

/// The f32 slice a contiguous layout covers.
pub(super) fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle::bail!("{what}: f32 only");
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => candle::bail!("{what}: needs a contiguous tensor"),
    }
}

/// The size of the last dimension, and how many rows of it there are.
pub(super) fn rows_of(shape: &Shape) -> Result<(usize, usize)> {
    let h = *shape.dims().last().unwrap_or(&1);
    if h == 0 {
        candle::bail!("an empty last dimension");
    }
    Ok((shape.elem_count() / h, h))
}

/// `x [.., H] + b [H]`.
pub fn bias_add(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 || kernels() == Kernels::Candle {
        return x.broadcast_add(b);
    }
    x.contiguous()?.apply_op2(&b.contiguous()?, BiasAdd)
}

/// `x [.., H] · w [H] + b [H]` after normalising each row of `x` to zero mean and unit
/// variance (biased, with `eps`): LayerNorm, as `candle_nn::ops::layer_norm_slow` computes it.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    if x.dtype() != DType::F32 || kernels() == Kernels::Candle {
        return candle_nn::ops::layer_norm_slow(x, w, b, eps);
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, LayerNormOp { eps })
}

/// Softmax over the last dimension, as `candle_nn::ops::softmax(x, D::Minus1)` computes it
/// (each row shifted by its maximum, so a masked key's `exp` underflows to exactly 0).
/// Composed, that is five tensor passes forward and the backward of each; here one pass each
/// way, the backward from the output alone: dx = y·(dy − Σ dy·y).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 || kernels() == Kernels::Candle {
        return candle_nn::ops::softmax(x, candle::D::Minus1);
    }
    x.contiguous()?.apply_op1(SoftmaxLastDim)
}

struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "icod-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let (_, h) = rows_of(l.shape())?;
        let mut out = Vec::with_capacity(x.len());
        softmax_rows_fast(x, &mut out, h);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let grad = grad.contiguous()?;
        Ok(Some(y.apply_op2_no_bwd(&grad, &SoftmaxBackward)?))
    }
}

/// Softmax of each row of `h` values of `x`, appended to `out`: the maximum, the
/// exponentials (in blocks) and their sum (in lanes) each one vectorised pass.
#[inline(always)]
fn softmax_rows(x: &[f32], out: &mut Vec<f32>, h: usize) {
    for row in x.chunks_exact(h) {
        let max = max(row);
        let start = out.len();
        for v in row.chunks(BLOCK) {
            let mut shifted = padded(v);
            for s in shifted.iter_mut() {
                *s -= max;
            }
            push(&exp_lanes(shifted), v.len(), out);
        }
        let y = &mut out[start..];
        let inv = 1.0 / sum(y);
        for y in y.iter_mut() {
            *y *= inv;
        }
    }
}

with_avx2!(fn softmax_backward_rows_fast(y: &[f32], dy: &[f32], h: usize, out: &mut Vec<f32>) = softmax_backward_rows);

/// dx = y·(dy − Σ dy·y) of each row of `h`, appended to `out`.
#[inline(always)]
fn softmax_backward_rows(y: &[f32], dy: &[f32], h: usize, out: &mut Vec<f32>) {
    for (y, dy) in y.chunks_exact(h).zip(dy.chunks_exact(h)) {
        let dot = dot(y, dy);
        for (y, d) in y.chunks(BLOCK).zip(dy.chunks(BLOCK)) {
            let n = y.len();
            let (y, d) = (padded(y), padded(d));
            let mut dx = [0f32; BLOCK];
            for i in 0..BLOCK {
                dx[i] = y[i] * (d[i] - dot);
            }
            push(&dx, n, out);
        }
    }
}

/// `(y, dy) → dx` of [`SoftmaxLastDim`], row by row.
pub(super) struct SoftmaxBackward;

impl CustomOp2 for SoftmaxBackward {
    fn name(&self) -> &'static str {
        "icod-softmax-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = slice(s1, l1, self.name())?;
        let dy = slice(s2, l2, self.name())?;
        let (_, h) = rows_of(l1.shape())?;
        if y.len() != dy.len() {
            candle::bail!("{}: output and gradient differ in size", self.name());
        }
        let mut out = Vec::with_capacity(y.len());
        softmax_backward_rows_fast(y, dy, h, &mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Exact GELU, x·Φ(x) = ½x(1 + erf(x/√2)), as candle's `gelu_erf`. Composed, its backward is
/// ten tensor passes; here one pass each way, with dGELU/dx = Φ(x) + x·φ(x).
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 || kernels() == Kernels::Candle {
        return x.gelu_erf();
    }
    x.contiguous()?.apply_op1(GeluErf)
}

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1/√(2π).
const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;

/// GELU of every element of `x`, in blocks (see [`BLOCK`]), appended to `out`.
#[inline(always)]
fn gelu(x: &[f32], out: &mut Vec<f32>) {
    for v in x.chunks(BLOCK) {
        let n = v.len();
        let v = padded(v);
        let mut scaled = [0f32; BLOCK];
        for (s, v) in scaled.iter_mut().zip(&v) {
            *s = v * FRAC_1_SQRT_2;
        }
        let erf = erf_lanes(scaled);
        let mut y = [0f32; BLOCK];
        for ((y, v), e) in y.iter_mut().zip(&v).zip(&erf) {
            *y = 0.5 * v * (1.0 + e);
        }
        push(&y, n, out);
    }
}

/// dGELU/dx · dy appended to `out`, Φ read back from the output (see [`GeluErfBackward`]).
#[inline(always)]
fn gelu_backward(x: &[f32], y: &[f32], dy: &[f32], out: &mut Vec<f32>) {
    for ((v, y), d) in x.chunks(BLOCK).zip(y.chunks(BLOCK)).zip(dy.chunks(BLOCK)) {
        let n = v.len();
        let (v, y, d) = (padded(v), padded(y), padded(d));
        let mut arg = [0f32; BLOCK];
        for (a, v) in arg.iter_mut().zip(&v) {
            *a = -0.5 * v * v;
        }
        let e = exp_lanes(arg);
        let mut dx = [0f32; BLOCK];
        for i in 0..BLOCK {
            let v = v[i];
            let cdf = if v.abs() > 1e-3 {
                y[i] / v
            } else {
                0.5 + v * FRAC_1_SQRT_2PI
            };
            let pdf = FRAC_1_SQRT_2PI * e[i];
            dx[i] = d[i] * (cdf + v * pdf);
        }
        push(&dx, n, out);
    }
}

struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "icod-gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let mut out = Vec::with_capacity(x.len());
        gelu_fast(x, &mut out);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let grad = grad.contiguous()?;
        Ok(Some(x.contiguous()?.apply_op3_no_bwd(
            y,
            &grad,
            &GeluErfBackward,
        )?))
    }
}

/// `(x, y, dy) → dx` of [`GeluErf`]. Φ(x) is read back from the output, y/x, instead of a
/// second erf (an `exp` fewer per element); near 0, where that quotient loses precision, it is
/// ½ + x·φ(0), off by under 1e-10 for |x| < 1e-3.
struct GeluErfBackward;

impl CustomOp3 for GeluErfBackward {
    fn name(&self) -> &'static str {
        "icod-gelu-erf-backward"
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
        let y = slice(s2, l2, self.name())?;
        let dy = slice(s3, l3, self.name())?;
        if x.len() != dy.len() || x.len() != y.len() {
            candle::bail!("{}: input, output and gradient differ in size", self.name());
        }
        let mut out = Vec::with_capacity(x.len());
        gelu_backward_fast(x, y, dy, &mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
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
        // A copy, then in place: `extend` from a zip of iterators stayed a scalar loop.
        let mut out = x.to_vec();
        for row in out.chunks_exact_mut(h) {
            for (y, b) in row.iter_mut().zip(b) {
                *y += b;
            }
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
pub(super) struct ColumnSum;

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

/// Mean and 1/sqrt(var + eps) of one row (two passes, as the composed version; each sum in
/// lanes, see [`sum_by`]).
#[inline(always)]
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = sum(row) / n;
    let var = sum_by(row, row, |v, _| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

with_avx2!(fn layer_norm_rows_fast(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut Vec<f32>) = layer_norm_rows);
with_avx2!(fn layer_norm_backward_rows_fast(x: &[f32], w: &[f32], dy: &[f32], eps: f32, out: &mut Vec<f32>) = layer_norm_backward_rows);

/// LayerNorm of each row of `x` (as long as `w` and `b`), appended to `out`.
#[inline(always)]
fn layer_norm_rows(x: &[f32], w: &[f32], b: &[f32], eps: f32, out: &mut Vec<f32>) {
    let h = w.len();
    for row in x.chunks_exact(h) {
        let (mean, rstd) = moments(row, eps);
        for ((v, w), b) in row.chunks(BLOCK).zip(w.chunks(BLOCK)).zip(b.chunks(BLOCK)) {
            let n = v.len();
            let (v, w, b) = (padded(v), padded(w), padded(b));
            let mut y = [0f32; BLOCK];
            for i in 0..BLOCK {
                y[i] = (v[i] - mean) * rstd * w[i] + b[i];
            }
            push(&y, n, out);
        }
    }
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
        layer_norm_rows_fast(x, w, b, self.eps, &mut out);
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

/// [`LayerNormBackward`]'s pass, appending `dx` (as long as `x`), then `dw`, then `db` to
/// `out`. The two row sums are lane sums ([`sum_by`]), so every loop here is SIMD.
#[inline(always)]
fn layer_norm_backward_rows(x: &[f32], w: &[f32], dy: &[f32], eps: f32, out: &mut Vec<f32>) {
    let h = w.len();
    let (mut dw, mut db) = (vec![0f32; h], vec![0f32; h]);
    let mut xhat = vec![0f32; h];
    let mut g = vec![0f32; h];
    for (row, dyr) in x.chunks_exact(h).zip(dy.chunks_exact(h)) {
        let (mean, rstd) = moments(row, eps);
        for (((((xh, g), v), d), w), (dw, db)) in xhat
            .iter_mut()
            .zip(g.iter_mut())
            .zip(row)
            .zip(dyr)
            .zip(w)
            .zip(dw.iter_mut().zip(db.iter_mut()))
        {
            *xh = (v - mean) * rstd;
            *g = d * w;
            *dw += d * *xh;
            *db += d;
        }
        let (mean_g, mean_gx) = (sum(&g) / h as f32, dot(&g, &xhat) / h as f32);
        // dx in place of g, which is not needed after it.
        for (g, xh) in g.iter_mut().zip(&xhat) {
            *g = rstd * (*g - mean_g - xh * mean_gx);
        }
        out.extend_from_slice(&g);
    }
    out.extend_from_slice(&dw);
    out.extend_from_slice(&db);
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
        if w.len() != h || dy.len() != x.len() {
            candle::bail!("{}: weight or gradient of the wrong size", self.name());
        }
        let n = x.len();
        let mut out = Vec::with_capacity(n + 2 * h);
        layer_norm_backward_rows_fast(x, w, dy, self.eps, &mut out);
        Ok((CpuStorage::F32(out), Shape::from(n + 2 * h)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_support::{weighted_sum, worst_and_scale};
    use candle::{Device, Var};

    /// max |a − b| / max |b|: the difference relative to the tensor's scale (entries near 0
    /// differ by float reordering alone).
    fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (worst, scale) = worst_and_scale(&a, &b);
        worst / scale.max(f32::MIN_POSITIVE)
    }

    fn var(shape: &[usize], seed: u64) -> Var {
        let dev = Device::Cpu;
        let n: usize = shape.iter().product();
        let vals: Vec<f32> = (0..n)
            .map(|i| (((i as u64 * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0)
            .collect();
        Var::from_tensor(&Tensor::from_vec(vals, shape, &dev).unwrap()).unwrap()
    }

    /// `fused` and `composed` agree in value (to `value_tol` of their scale), and the gradients
    /// of one weighted loss through each agree for every var in `vars` (to 1e-5), none zero.
    fn assert_agree(fused: &Tensor, composed: &Tensor, vars: &[&Var], value_tol: f32) {
        let d = rel_diff(fused, composed);
        assert!(d < value_tol, "values differ by {d} of their scale");
        let gf = weighted_sum(fused).backward().unwrap();
        let gc = weighted_sum(composed).backward().unwrap();
        for (i, v) in vars.iter().enumerate() {
            let (f, c) = (gf.get(v).unwrap(), gc.get(v).unwrap());
            let d = rel_diff(f, c);
            assert!(
                d < 1e-5,
                "input {i}: gradients differ by {d} of their scale"
            );
            let size = f
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(size > 0.0, "input {i}: no gradient");
        }
    }

    #[test]
    fn bias_add_matches_broadcast_add_in_values_and_gradients() {
        let x = var(&[3, 5, 7], 1);
        let b = var(&[7], 2);
        let fused = bias_add(x.as_tensor(), b.as_tensor()).unwrap();
        let composed = x.as_tensor().broadcast_add(b.as_tensor()).unwrap();
        assert_agree(&fused, &composed, &[&x, &b], 1e-6);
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
            assert_agree(&fused, &composed, &[&x, &w, &b], 1e-5);
        }
    }

    #[test]
    fn softmax_matches_candles_in_values_and_gradients_with_masked_keys() {
        let x = var(&[2, 3, 4, 9], 8);
        // A key masked as the attention masks it (−1e9 added): probability exactly 0.
        let mask: Vec<f32> = (0..9).map(|j| if j == 7 { -1e9 } else { 0.0 }).collect();
        let mask = Tensor::from_vec(mask, 9, &Device::Cpu).unwrap();
        let scores = x.as_tensor().broadcast_add(&mask).unwrap();
        let fused = softmax_last_dim(&scores).unwrap();
        let composed = candle_nn::ops::softmax(&scores, candle::D::Minus1).unwrap();
        let masked = fused.narrow(3, 7, 1).unwrap().flatten_all().unwrap();
        assert!(masked.to_vec1::<f32>().unwrap().iter().all(|p| *p == 0.0));
        assert_agree(&fused, &composed, &[&x], 1e-6);
    }

    #[test]
    fn gelu_matches_candles_in_values_and_gradients() {
        let x = var(&[4, 33], 9);
        let x3 = (x.as_tensor() * 3.0).unwrap();
        let fused = gelu_erf(&x3).unwrap();
        let composed = x3.gelu_erf().unwrap();
        assert_agree(&fused, &composed, &[&x], 1e-6);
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
