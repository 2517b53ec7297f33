//! `x · wᵀ + b` as one op with its own backward (issue 15).
//!
//! Why not `x.matmul(&w.t())` and a bias add: autograd then keeps both the product and the
//! biased product alive until backward (one more `[rows, out]` tensor per layer), and the
//! gradient of `w` arrives as the transpose of `(gradᵀ · x)ᵀ`, a strided view that has to be
//! copied and added element by element every time the layer is used (six times per rollout in
//! the cross-modal encoders). Here the forward is one gemm call and a pass adding the bias, and
//! the backward computes `dw = gradᵀ · x` directly in `w`'s own `[out, in]` layout.

use std::mem::MaybeUninit;

use candle::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Module, Result, Shape, Tensor};

use super::fused::{kernels, slice, ColumnSum, Kernels};

/// Below this many rows, and for at least [`TRANSPOSED_MIN_OUTPUTS`] outputs, `x · wᵀ` is
/// computed as `(w · xᵀ)ᵀ`. Written `[rows, out]` directly, gemm packs the whole weight into
/// its kernel's layout at every call, which for a few rows costs more than the product (a
/// third of a paper-l decision step at batch 1); transposed, the weight is read in place and
/// only the few input rows are packed. The result lands in a scratch `[out, rows]` and is
/// transposed into place with the bias ([`transpose_adding_bias`]). Measured at batch 1
/// (issue 15, `icod bench infer`, decision steps/s): raising the bound from 32 to 64 rows, so
/// that the panorama's 36 views and the local encoder's 38 tokens take this path, gave paper-l
/// 9.7 → 13.5 and paper-b 36.7 → 41; 128 rows was no better; lowering the width bound from 384
/// to 128 once the transpose was tiled gave paper-m and paper-s +5–10 %.
const SMALL_PRODUCT_ROWS: usize = 64;
const TRANSPOSED_MIN_OUTPUTS: usize = 128;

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

    /// `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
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

/// `dst [rows, out] = scratchᵀ + bias`, from `scratch [out, rows]`, in 8 × 8 tiles. A plain
/// element-by-element transpose wrote with a stride of `out` floats and cost as much as the
/// product itself for paper-s at batch 1 (9 % of a decision step); a full tile is transposed
/// in registers when the CPU has AVX. Either way each value is one addition, so both paths
/// compute the same bits.
///
/// It writes every element of `dst[..rows · out]` (the tiles cover both dimensions), so `dst`
/// need not be initialised: zero-filling it first was ~0.7 % of a paper-s decision step at
/// batch 1 (perf).
fn transpose_adding_bias(
    scratch: &[f32],
    rows: usize,
    out: usize,
    bias: Option<&[f32]>,
    dst: &mut [MaybeUninit<f32>],
) {
    const T: usize = 8;
    assert!(scratch.len() >= rows * out && dst.len() >= rows * out);
    assert!(bias.is_none_or(|b| b.len() >= out));
    #[cfg(target_arch = "x86_64")]
    let avx = std::is_x86_feature_detected!("avx");
    // Tile starts: every 8, the last one moved back to end at `n` when n ≥ 8 (tiles then
    // overlap, writing the same values twice, so every tile is a full one).
    let starts = |n: usize| {
        (0..n)
            .step_by(T)
            .map(move |s| if n >= T { s.min(n - T) } else { s })
    };
    for o0 in starts(out) {
        let ow = T.min(out - o0);
        for r0 in starts(rows) {
            let rw = T.min(rows - r0);
            #[cfg(target_arch = "x86_64")]
            if avx && ow == T && rw == T {
                // SAFETY: the CPU has AVX; the tile's eight columns of eight floats in
                // `scratch`, its eight rows in `dst` and `bias[o0..o0 + 8]` are in bounds
                // (asserted lengths, o0 + 8 ≤ out, r0 + 8 ≤ rows).
                unsafe {
                    transpose_tile_avx(
                        scratch.as_ptr().add(o0 * rows + r0),
                        rows,
                        dst.as_mut_ptr().add(r0 * out + o0).cast::<f32>(),
                        out,
                        bias.map(|b| b.as_ptr().add(o0)),
                    )
                };
                continue;
            }
            for i in 0..rw {
                let start = (r0 + i) * out + o0;
                for (j, y) in dst[start..start + ow].iter_mut().enumerate() {
                    let v = scratch[(o0 + j) * rows + r0 + i];
                    y.write(match bias {
                        Some(b) => v + b[o0 + j],
                        None => v,
                    });
                }
            }
        }
    }
}

/// One 8 × 8 tile: `dst[i·dst_stride + j] = src[j·src_stride + i] (+ bias[j])`, by the usual
/// unpack / shuffle / lane-permute sequence.
///
/// # Safety
/// The CPU has AVX; `src` holds 8 rows of 8 floats `src_stride` apart, `dst` 8 rows of 8 floats
/// `dst_stride` apart, `bias` (if any) 8 floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn transpose_tile_avx(
    src: *const f32,
    src_stride: usize,
    dst: *mut f32,
    dst_stride: usize,
    bias: Option<*const f32>,
) {
    use std::arch::x86_64::*;
    let r: [__m256; 8] = std::array::from_fn(|j| _mm256_loadu_ps(src.add(j * src_stride)));
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    let rows = [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ];
    for (i, row) in rows.into_iter().enumerate() {
        let row = match bias {
            Some(b) => _mm256_add_ps(row, _mm256_loadu_ps(b)),
            None => row,
        };
        _mm256_storeu_ps(dst.add(i * dst_stride), row);
    }
}

/// A row-major `[m, n]` matrix, read by gemm through its column and row strides.
#[derive(Clone, Copy)]
struct Strided {
    ptr: *const f32,
    col_stride: isize,
    row_stride: isize,
}

impl Strided {
    /// `v` as the row-major matrix it is, rows `width` floats long.
    fn row_major(v: &[f32], width: usize) -> Self {
        Self {
            ptr: v.as_ptr(),
            col_stride: 1,
            row_stride: width as isize,
        }
    }

    /// The transpose of the row-major matrix `v` with rows `width` floats long, read in place:
    /// its element (i, j) is `v[j · width + i]`.
    fn transposed(v: &[f32], width: usize) -> Self {
        Self {
            ptr: v.as_ptr(),
            col_stride: width as isize,
            row_stride: 1,
        }
    }
}

/// gemm's threads: candle's count, through rayon only when it is more than one.
fn gemm_parallelism() -> gemm::Parallelism {
    match candle::utils::get_num_threads() {
        threads if threads > 1 => gemm::Parallelism::Rayon(threads),
        _ => gemm::Parallelism::None,
    }
}

/// `lhs [m, k] · rhs [k, n]` as a new row-major `[m, n]` vector, written by gemm into memory
/// it is not zero-filled first: the zero-fill of every layer's output was 4 % of a paper-s
/// decision step at batch 8 (perf), and gemm with `read_dst = false` writes every element
/// without reading it.
///
/// # Safety
/// `lhs` covers an `[m, k]` and `rhs` a `[k, n]` matrix through their strides, and `k ≥ 1`.
unsafe fn product_into_new(
    (m, n, k): (usize, usize, usize),
    lhs: Strided,
    rhs: Strided,
    parallelism: gemm::Parallelism,
) -> Vec<f32> {
    let len = m * n;
    let mut dst = Vec::<f32>::with_capacity(len);
    // SAFETY: the destination has room for m × n floats, row-major; the caller vouches for
    // the operands.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.ptr,
            lhs.col_stride,
            lhs.row_stride,
            rhs.ptr,
            rhs.col_stride,
            rhs.row_stride,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
        // SAFETY: with read_dst = false and k ≥ 1, gemm wrote all m × n floats.
        dst.set_len(len);
    }
    dst
}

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
        if rows == 0 || out == 0 || inp == 0 {
            let dst = match bias {
                Some(b) => b.repeat(rows),
                None => vec![0f32; rows * out],
            };
            return Ok((CpuStorage::F32(dst), Shape::from((rows, out))));
        }
        let parallelism = gemm_parallelism();
        // dst = lhs · rhs (gemm's `read_dst = true`, starting from the bias, measured ~10 %
        // slower for paper-l's few-row products at batch 1), then + bias row by row.
        if rows < SMALL_PRODUCT_ROWS && out >= TRANSPOSED_MIN_OUTPUTS {
            // [out, rows] = w · xᵀ into a row-major scratch, then transposed into dst.
            // Not straight into dst through strides: gemm picks its kernel by the
            // destination's layout, and written that way it ran as the slow few-row
            // product again (paper-l at batch 1: 8.4 against 9.3 decision steps/s).
            // SAFETY: w is out × inp and x rows × inp, contiguous row-major: w as a row-major
            // [out, inp], x read as xᵀ [inp, rows] (column stride inp, row stride 1); inp ≥ 1.
            let scratch = unsafe {
                product_into_new(
                    (out, rows, inp),
                    Strided::row_major(w, inp),
                    Strided::transposed(x, inp),
                    parallelism,
                )
            };
            let len = rows * out;
            let mut dst = Vec::with_capacity(len);
            transpose_adding_bias(
                &scratch,
                rows,
                out,
                bias,
                &mut dst.spare_capacity_mut()[..len],
            );
            // SAFETY: `transpose_adding_bias` wrote all `len` elements.
            unsafe { dst.set_len(len) };
            return Ok((CpuStorage::F32(dst), Shape::from((rows, out))));
        }
        // dst [rows, out] = x · wᵀ: element (k, o) of wᵀ is w[o·inp + k].
        // SAFETY: x is a row-major [rows, inp] and w [out, inp], read as wᵀ [inp, out];
        // inp ≥ 1.
        let mut dst = unsafe {
            product_into_new(
                (rows, out, inp),
                Strided::row_major(x, inp),
                Strided::transposed(w, inp),
                parallelism,
            )
        };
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
    ///
    /// Each is the gemm call candle's `matmul` makes for it (same sizes, strides and
    /// threads, so the same bits), written into memory not zero-filled first
    /// ([`product_into_new`]): candle's zero-fill of the two gradients was 1.5 % of a paper-l
    /// training iteration on one thread (perf).
    fn input_and_weight_grads(x: &Tensor, w: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor)> {
        let (rows, out) = dy.dims2()?;
        let (x_rows, inp) = x.dims2()?;
        if w.dims2()? != (out, inp) || x_rows != rows {
            candle::bail!(
                "icod-linear backward: dy {:?}, x {:?}, w {:?}",
                dy.dims(),
                x.dims(),
                w.dims()
            );
        }
        if rows == 0 || out == 0 || inp == 0 || dy.dtype() != DType::F32 {
            return Ok((dy.matmul(w)?, dy.t()?.matmul(x)?));
        }
        let (dy_s, dy_l) = dy.storage_and_layout();
        let (x_s, x_l) = x.storage_and_layout();
        let (w_s, w_l) = w.storage_and_layout();
        let (candle::Storage::Cpu(dy_s), candle::Storage::Cpu(x_s), candle::Storage::Cpu(w_s)) =
            (&*dy_s, &*x_s, &*w_s)
        else {
            candle::bail!("icod-linear backward: CPU tensors only");
        };
        let name = "icod-linear backward";
        let (dy_v, x_v, w_v) = (
            slice(dy_s, dy_l, name)?,
            slice(x_s, x_l, name)?,
            slice(w_s, w_l, name)?,
        );
        let parallelism = gemm_parallelism();
        // SAFETY: dy is a contiguous row-major [rows, out], w [out, inp] and x [rows, inp]
        // (checked above); dyᵀ [out, rows] reads dy with column stride `out` and row stride 1,
        // as candle's strided `dy.t()` does. out ≥ 1 and rows ≥ 1.
        let (dx, dw) = unsafe {
            (
                product_into_new(
                    (rows, inp, out),
                    Strided::row_major(dy_v, out),
                    Strided::row_major(w_v, inp),
                    parallelism,
                ),
                product_into_new(
                    (out, inp, rows),
                    Strided::transposed(dy_v, out),
                    Strided::row_major(x_v, inp),
                    parallelism,
                ),
            )
        };
        Ok((
            Tensor::from_vec(dx, (rows, inp), x.device())?,
            Tensor::from_vec(dw, (out, inp), w.device())?,
        ))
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

    /// The backward's two products are candle's `matmul` of them, to the bit (the gemm call is
    /// the same), for few rows and many.
    #[test]
    fn backward_products_are_candles_matmul_bit_for_bit() {
        let dev = Device::Cpu;
        for (rows, out, inp) in [(1, 5, 3), (7, 40, 24), (SMALL_PRODUCT_ROWS + 5, 130, 96)] {
            let x = Tensor::randn(0f32, 1.0, (rows, inp), &dev).unwrap();
            let w = Tensor::randn(0f32, 1.0, (out, inp), &dev).unwrap();
            let dy = Tensor::randn(0f32, 1.0, (rows, out), &dev).unwrap();
            let (dx, dw) = LinearOp::input_and_weight_grads(&x, &w, &dy).unwrap();
            let want_dx = dy.matmul(&w).unwrap();
            let want_dw = dy.t().unwrap().matmul(&x).unwrap();
            assert_eq!(dx.dims(), want_dx.dims());
            assert_eq!(dw.dims(), want_dw.dims());
            let bits = |t: &Tensor| -> Vec<u32> {
                t.flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .map(|v| v.to_bits())
                    .collect()
            };
            assert_eq!(bits(&dx), bits(&want_dx), "dx at {rows}×{out}×{inp}");
            assert_eq!(bits(&dw), bits(&want_dw), "dw at {rows}×{out}×{inp}");
        }
        // Mismatched operands are refused, not read out of bounds.
        let x = Tensor::zeros((4, 3), DType::F32, &dev).unwrap();
        let w = Tensor::zeros((5, 2), DType::F32, &dev).unwrap();
        let dy = Tensor::zeros((4, 5), DType::F32, &dev).unwrap();
        let err = LinearOp::input_and_weight_grads(&x, &w, &dy).unwrap_err();
        assert!(err.to_string().contains("icod-linear backward"), "{err}");
    }

    /// Both ways of computing a product — rows × weightᵀ, and (weight × rowsᵀ)ᵀ for a few rows
    /// of a wide layer — with and without a bias give candle_nn's values and gradients for
    /// every variable (to 1e-5 of their scale), none of them zero.
    #[test]
    fn linear_matches_candle_nn_for_few_and_many_rows_with_and_without_bias() {
        let dev = Device::Cpu;
        // Not a multiple of the transpose's 8 × 8 tiles, so its overlapping last tiles run too.
        let out = TRANSPOSED_MIN_OUTPUTS + 3;
        let w = Var::randn(0f32, 0.1, (out, 24), &dev).unwrap();
        let b = Var::randn(0f32, 0.1, out, &dev).unwrap();
        for with_bias in [true, false] {
            let bias = with_bias.then(|| b.as_tensor().clone());
            let ours = Linear::new(w.as_tensor().clone(), bias.clone());
            let theirs = candle_nn::Linear::new(w.as_tensor().clone(), bias);
            for rows in [3, 13, SMALL_PRODUCT_ROWS + 5] {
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

    /// The tiled transpose (register tiles, overlapping last tiles, the scalar path for fewer
    /// than 8 rows or outputs) writes exactly `scratch[o, r] (+ bias[o])` at `dst[r, o]`.
    #[test]
    fn transpose_adding_bias_is_the_plain_transpose_bit_for_bit() {
        for rows in [1, 5, 8, 9, 16, 21] {
            for out in [1, 7, 8, 12, 24, 27] {
                let scratch: Vec<f32> = (0..rows * out).map(|i| i as f32 * 0.37 - 3.0).collect();
                let bias: Vec<f32> = (0..out).map(|o| 0.01 * o as f32 - 0.05).collect();
                for with_bias in [false, true] {
                    let b = with_bias.then_some(bias.as_slice());
                    let mut dst = vec![MaybeUninit::new(f32::NAN); rows * out];
                    transpose_adding_bias(&scratch, rows, out, b, &mut dst);
                    // SAFETY: every element was initialised (to NaN) before the call.
                    let dst: Vec<f32> = dst.iter().map(|v| unsafe { v.assume_init() }).collect();
                    for r in 0..rows {
                        for o in 0..out {
                            let v = scratch[o * rows + r];
                            let want = if with_bias { v + bias[o] } else { v };
                            assert_eq!(
                                dst[r * out + o].to_bits(),
                                want.to_bits(),
                                "[{r}, {o}] of {rows} × {out} (bias {with_bias})"
                            );
                        }
                    }
                }
            }
        }
    }
}
