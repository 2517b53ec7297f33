//! `x · wᵀ + b` as one op with its own backward (issue 15).
//!
//! Why not `x.matmul(&w.t())` and a bias add: autograd then keeps both the product and the
//! biased product alive until backward (one more `[rows, out]` tensor per layer), and the
//! gradient of `w` arrives as the transpose of `(gradᵀ · x)ᵀ`, a strided view that has to be
//! copied and added element by element every time the layer is used (six times per rollout in
//! the cross-modal encoders). Here the forward is one gemm call and a pass adding the bias, and
//! the backward computes `dw = gradᵀ · x` directly in `w`'s own `[out, in]` layout.

use candle::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Module, Result, Shape, Tensor};

use super::fused::{kernels, slice, ColumnSum, Kernels};

/// Below this many rows, and for at least [`TRANSPOSED_MIN_OUTPUTS`] outputs, `x · wᵀ` is
/// computed as `(w · xᵀ)ᵀ`. gemm's AVX-512 kernel works on 64 rows at a time, so a product of
/// a few rows (the global encoder's nodes in a decision step at batch 1) wasted most of it;
/// transposed, the rows are the weight's outputs and the few inputs the columns. Measured at
/// batch 1 (issue 15): paper-l (768 outputs) +25–30 % decision steps/s, paper-b (384) +9 %,
/// paper-m (256) even, paper-s (128) −6 to −15 %; hence both bounds. gemm writes the result
/// through strides, so either way it lands as `[rows, out]`.
const SMALL_PRODUCT_ROWS: usize = 32;
const TRANSPOSED_MIN_OUTPUTS: usize = 384;

/// `x · wᵀ + b` over the last dimension; variables `weight [out, in]` and `bias [out]`, as
/// `candle_nn::Linear` computes them. One 2-D product over all rows of `x`: candle_nn's version
/// broadcasts `w` over the batch for a 3-D `x`, and the backward of that broadcast (and of the
/// bias's) sums over leading dimensions in candle's slow strided loop.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if kernels() == Kernels::Candle || x.dtype() != DType::F32 {
            return candle_nn::Linear::new(self.weight.clone(), self.bias.clone()).forward(x);
        }
        let dims = x.dims().to_vec();
        let inp = *dims.last().expect("a tensor with dimensions");
        let rows = x.elem_count() / inp.max(1);
        let x2 = x.reshape((rows, inp))?.contiguous()?;
        let w = self.weight.contiguous()?;
        let y = match &self.bias {
            Some(b) => x2.apply_op3(&w, &b.contiguous()?, LinearOp)?,
            None => x2.apply_op2(&w, LinearOp)?,
        };
        let mut out = dims;
        *out.last_mut().expect("a tensor with dimensions") = w.dim(0)?;
        y.reshape(out)
    }
}

struct LinearOp;

impl LinearOp {
    /// `x [rows, inp] · w [out, inp]ᵀ (+ b [out])` as a `[rows, out]` row-major vector.
    fn product(
        &self,
        (x, lx): (&CpuStorage, &Layout),
        (w, lw): (&CpuStorage, &Layout),
        bias: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (rows, inp) = lx.shape().dims2()?;
        let (out, w_inp) = lw.shape().dims2()?;
        if w_inp != inp {
            candle::bail!("icod-linear: input width {inp}, weight [{out}, {w_inp}]");
        }
        let x = slice(x, lx, "icod-linear")?;
        let w = slice(w, lw, "icod-linear")?;
        let bias = match bias {
            Some((b, lb)) => {
                let b = slice(b, lb, "icod-linear")?;
                if b.len() != out {
                    candle::bail!("icod-linear: {} biases for {out} outputs", b.len());
                }
                Some(b)
            }
            None => None,
        };
        let mut dst = vec![0f32; rows * out];
        if rows == 0 || out == 0 {
            return Ok((CpuStorage::F32(dst), Shape::from((rows, out))));
        }
        let threads = candle::utils::get_num_threads();
        let parallelism = if threads > 1 {
            gemm::Parallelism::Rayon(threads)
        } else {
            gemm::Parallelism::None
        };
        let (inp_i, out_i) = (inp as isize, out as isize);
        // dst = lhs · rhs (gemm's `read_dst = true`, starting from the bias, measured ~10 %
        // slower for paper-l's few-row products at batch 1), then + bias row by row.
        // SAFETY: every pointer covers its matrix: x is rows × inp, w is out × inp, dst is
        // rows × out, each contiguous row-major, and the strides below stay inside them.
        unsafe {
            if rows < SMALL_PRODUCT_ROWS && out >= TRANSPOSED_MIN_OUTPUTS {
                // [out, rows] = w · xᵀ into a row-major scratch, then transposed into dst.
                // Not straight into dst through strides: gemm picks its kernel by the
                // destination's layout, and written that way it ran as the slow few-row
                // product again (paper-l at batch 1: 8.4 against 9.3 decision steps/s).
                let mut scratch = vec![0f32; out * rows];
                gemm::gemm(
                    out,
                    rows,
                    inp,
                    scratch.as_mut_ptr(),
                    1,
                    rows as isize,
                    false,
                    w.as_ptr(),
                    1,
                    inp_i,
                    x.as_ptr(),
                    inp_i,
                    1,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    parallelism,
                );
                for (o, column) in scratch.chunks_exact(rows).enumerate() {
                    for (r, v) in column.iter().enumerate() {
                        dst[r * out + o] = *v;
                    }
                }
            } else {
                // dst [rows, out] = x · wᵀ: element (k, o) of wᵀ is w[o·inp + k].
                gemm::gemm(
                    rows,
                    out,
                    inp,
                    dst.as_mut_ptr(),
                    1,
                    out_i,
                    false,
                    x.as_ptr(),
                    1,
                    inp_i,
                    w.as_ptr(),
                    inp_i,
                    1,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    parallelism,
                )
            }
        }
        if let Some(b) = bias {
            for row in dst.chunks_exact_mut(out) {
                for (y, b) in row.iter_mut().zip(b) {
                    *y += b;
                }
            }
        }
        Ok((CpuStorage::F32(dst), Shape::from((rows, out))))
    }

    /// `(dx, dw)` of `y = x · wᵀ (+ b)`: `dx = dy · w`, `dw = dyᵀ · x` (in `w`'s layout).
    fn input_and_weight_grads(x: &Tensor, w: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok((dy.matmul(w)?, dy.t()?.matmul(x)?))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "icod-linear"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        w: &CpuStorage,
        lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.product((x, lx), (w, lw), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw) = Self::input_and_weight_grads(x, w, &dy.contiguous()?)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "icod-linear"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        w: &CpuStorage,
        lw: &Layout,
        b: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.product((x, lx), (w, lw), Some((b, lb)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (dx, dw) = Self::input_and_weight_grads(x, w, &dy)?;
        let db = dy.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_support::worst_and_scale;
    use candle::{Device, Var};

    /// Both ways of computing a product — rows × weightᵀ, and (weight × rowsᵀ)ᵀ for a few rows
    /// of a wide layer — with and without a bias give candle_nn's values and gradients for
    /// every variable (to 1e-5 of their scale), none of them zero.
    #[test]
    fn linear_matches_candle_nn_for_few_and_many_rows_with_and_without_bias() {
        let dev = Device::Cpu;
        let out = TRANSPOSED_MIN_OUTPUTS;
        let w = Var::randn(0f32, 0.1, (out, 24), &dev).unwrap();
        let b = Var::randn(0f32, 0.1, out, &dev).unwrap();
        for with_bias in [true, false] {
            let bias = with_bias.then(|| b.as_tensor().clone());
            let ours = Linear::new(w.as_tensor().clone(), bias.clone());
            let theirs = candle_nn::Linear::new(w.as_tensor().clone(), bias);
            for rows in [3, SMALL_PRODUCT_ROWS + 5] {
                let x = Var::randn(0f32, 1.0, (1, rows, 24), &dev).unwrap();
                let target = Tensor::randn(0f32, 1.0, (1, rows, out), &dev).unwrap();
                let vars: Vec<&Var> = if with_bias {
                    vec![&w, &b, &x]
                } else {
                    vec![&w, &x]
                };
                let run = |m: &dyn Module| {
                    let y = m.forward(x.as_tensor()).unwrap();
                    let g = (&y * &target)
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .backward()
                        .unwrap();
                    let grads: Vec<Tensor> = vars
                        .iter()
                        .map(|v| g.get(v.as_tensor()).unwrap().flatten_all().unwrap())
                        .collect();
                    (y.flatten_all().unwrap(), grads)
                };
                let ((y1, g1), (y2, g2)) = (run(&ours), run(&theirs));
                let close = |a: &Tensor, b: &Tensor, what: &str| {
                    let (a, b) = (a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
                    let (d, s) = worst_and_scale(&a, &b);
                    assert!(
                        s > 0.0 && d <= 1e-5 * s,
                        "{what} at {rows} rows (bias {with_bias}): {d} of {s}"
                    );
                };
                close(&y1, &y2, "output");
                for (i, (a, b)) in g1.iter().zip(&g2).enumerate() {
                    close(a, b, &format!("gradient {i}"));
                }
            }
        }
    }
}
