//! A lookup table: rows for integer ids, as one op whose backward writes the table's gradient
//! directly (issue 15).
//!
//! Why not `weight.index_select(ids, 0)`: candle's backward of that starts from a tensor of
//! zeros the table's shape and `index_add`s into a copy of it, two full passes over the table
//! for the few hundred rows a batch looks up. The paper presets' word table has 50,265 rows (at
//! paper-l's width, 154 MB): in a paper-l training iteration on two threads those passes were
//! ~5 % of the time (perf), most of it the kernel faulting in the copy's fresh pages. Here the
//! gradient is one zeroed allocation (pages the OS maps only when written) with the looked-up
//! rows added in id order, as `index_add` adds them: the same bits for a lookup's gradient
//! (tested). Where one backward pass reaches a table through several lookups (S1 rolls an
//! instruction out twice), `index_add` added each lookup's rows into the running total, while
//! here each lookup's gradient is summed first and then added: float rounding, which moved a
//! tiny S1 run's first gradient norm by 3e-10 relative.

use candle::backend::BackendStorage;
use candle::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use candle_nn::VarBuilder;

use super::fused::{kernels, slice, Kernels};
use super::layers::ZERO;

/// A lookup table `[n, dim]` (variable `weight`).
#[derive(Debug, Clone)]
pub(crate) struct Embedding {
    weight: Tensor,
}

impl Embedding {
    pub(crate) fn new(n: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints((n, dim), "weight", ZERO)?,
        })
    }

    /// Rows for integer ids of any shape `[..]` → `[.., dim]`.
    pub(crate) fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        let mut dims = ids.dims().to_vec();
        dims.push(self.weight.dim(1)?);
        let ids = ids.flatten_all()?.contiguous()?;
        let rows = if kernels() == Kernels::Candle || self.weight.dtype() != DType::F32 {
            self.weight.index_select(&ids, 0)?
        } else {
            self.weight.contiguous()?.apply_op2(&ids, Lookup)?
        };
        rows.reshape(dims)
    }

    /// One row as `[1, 1, dim]`, for special tokens.
    pub(crate) fn row(&self, id: usize) -> Result<Tensor> {
        self.weight.narrow(0, id, 1)?.unsqueeze(0)
    }

    pub(crate) fn rows(&self) -> usize {
        self.weight.dim(0).unwrap_or(0)
    }
}

/// `ids` (u32 or i64, contiguous, one dimension) as row numbers of a table of `rows` rows.
fn row_numbers(ids: &CpuStorage, layout: &Layout, rows: usize, what: &str) -> Result<Vec<usize>> {
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle::bail!("{what}: needs contiguous ids");
    };
    let ids: Vec<i64> = match ids {
        CpuStorage::U32(v) => v[start..end].iter().map(|&i| i64::from(i)).collect(),
        CpuStorage::I64(v) => v[start..end].to_vec(),
        other => candle::bail!("{what}: ids must be u32 or i64, not {:?}", other.dtype()),
    };
    ids.into_iter()
        .map(|id| match usize::try_from(id) {
            Ok(row) if row < rows => Ok(row),
            _ => candle::bail!("{what}: id {id} is outside the table's {rows} rows"),
        })
        .collect()
}

/// `weight [n, dim]`, `ids [k]` → the `k` rows `[k, dim]`.
struct Lookup;

impl CustomOp2 for Lookup {
    fn name(&self) -> &'static str {
        "icod-embedding"
    }

    fn cpu_fwd(
        &self,
        w: &CpuStorage,
        lw: &Layout,
        ids: &CpuStorage,
        li: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, dim) = lw.shape().dims2()?;
        let w = slice(w, lw, self.name())?;
        let ids = row_numbers(ids, li, n, self.name())?;
        let mut out = Vec::with_capacity(ids.len() * dim);
        for row in &ids {
            out.extend_from_slice(&w[row * dim..(row + 1) * dim]);
        }
        Ok((CpuStorage::F32(out), Shape::from((ids.len(), dim))))
    }

    fn bwd(
        &self,
        w: &Tensor,
        ids: &Tensor,
        _rows: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dw = grad
            .contiguous()?
            .apply_op2_no_bwd(ids, &RowsAdded { rows: w.dim(0)? })?;
        Ok((Some(dw), None))
    }
}

/// `grad [k, dim]`, `ids [k]` → `[rows, dim]`: zeros, with row `ids[j]` += `grad[j]` for each
/// `j` in order.
struct RowsAdded {
    rows: usize,
}

impl CustomOp2 for RowsAdded {
    fn name(&self) -> &'static str {
        "icod-embedding-backward"
    }

    fn cpu_fwd(
        &self,
        grad: &CpuStorage,
        lg: &Layout,
        ids: &CpuStorage,
        li: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (k, dim) = lg.shape().dims2()?;
        let grad = slice(grad, lg, self.name())?;
        let ids = row_numbers(ids, li, self.rows, self.name())?;
        if ids.len() != k {
            candle::bail!("{}: {} ids for {k} gradient rows", self.name(), ids.len());
        }
        // `vec![0.0; n]` is a zeroed allocation: the OS maps its pages as they are written.
        let mut dw = vec![0f32; self.rows * dim];
        for (g, row) in grad.chunks_exact(dim.max(1)).zip(&ids) {
            for (d, g) in dw[row * dim..(row + 1) * dim].iter_mut().zip(g) {
                *d += g;
            }
        }
        Ok((CpuStorage::F32(dw), Shape::from((self.rows, dim))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::with_kernels;
    use candle::{Device, Var};
    use candle_nn::VarMap;

    fn table(n: usize, dim: usize) -> (VarMap, Embedding) {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let e = Embedding::new(n, dim, vb.pp("t")).unwrap();
        // Distinct values, so a wrong row shows.
        let w: Vec<f32> = (0..n * dim).map(|i| (i as f32 * 0.37).sin()).collect();
        map.all_vars()[0]
            .set(&Tensor::from_vec(w, (n, dim), &Device::Cpu).unwrap())
            .unwrap();
        (map, e)
    }

    /// Rows and the table's gradient as candle's `index_select` gives them, bit for bit, with
    /// repeated ids (their gradients add) and rows never looked up (zero gradient).
    #[test]
    fn lookup_and_its_gradient_match_index_select_bit_for_bit() {
        let (map, e) = table(7, 5);
        let w: Var = map.all_vars()[0].clone();
        let ids = Tensor::new(&[[3u32, 0, 3], [6, 3, 1]], &Device::Cpu).unwrap();
        // A loss that weighs every output element differently.
        let weights = Tensor::arange(0f32, 30.0, &Device::Cpu)
            .unwrap()
            .affine(0.1, -1.3)
            .unwrap()
            .reshape((2, 3, 5))
            .unwrap();
        let run = |k: Kernels| {
            with_kernels(k, || {
                let rows = e.forward(&ids).unwrap();
                let loss = (&rows * &weights).unwrap().sum_all().unwrap();
                let grads = loss.backward().unwrap();
                (
                    rows.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    grads.get(&w).unwrap().to_vec2::<f32>().unwrap(),
                )
            })
        };
        let (rows, dw) = run(Kernels::Fused);
        let (want_rows, want_dw) = run(Kernels::Candle);
        assert_eq!(rows, want_rows);
        assert_eq!(dw, want_dw);
        // By hand: row 3 is looked up three times, so its gradient is the sum of three rows
        // of the loss's weights (positions 0, 2 and 4 of the six looked-up rows).
        let wts = weights.reshape((6, 5)).unwrap().to_vec2::<f32>().unwrap();
        for c in 0..5 {
            assert_eq!(dw[3][c], wts[0][c] + wts[2][c] + wts[4][c]);
            assert_eq!(dw[6][c], wts[3][c]);
        }
        for never in [2, 4, 5] {
            assert!(dw[never].iter().all(|&g| g == 0.0), "row {never}");
        }
        assert!(dw[0].iter().chain(&dw[1]).all(|&g| g != 0.0));
    }

    #[test]
    fn an_id_outside_the_table_is_an_error_naming_it() {
        let (_map, e) = table(4, 3);
        for ids in [
            Tensor::new(&[1u32, 4], &Device::Cpu).unwrap(),
            Tensor::new(&[-1i64], &Device::Cpu).unwrap(),
        ] {
            let err = e.forward(&ids).unwrap_err().to_string();
            assert!(err.contains("outside the table's 4 rows"), "{err}");
        }
        let err = e
            .forward(&Tensor::new(&[1f32], &Device::Cpu).unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("ids must be u32 or i64"), "{err}");
    }
}
