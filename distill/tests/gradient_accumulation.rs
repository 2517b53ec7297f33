//! The vendored candle's gradient accumulation (`vendor/README.md`): a gradient that arrives
//! several times is summed in the stored tensor's own memory when nothing else shares it, and
//! a transposed weight gradient is copied and added in blocks. These tests hold the sums to
//! hand-computed values in the cases where writing in place would be wrong if the ownership
//! check were: two variables handed one gradient tensor, and a gradient that is a view.

use candle::{Device, Tensor, Var};

fn var(values: &[f32], shape: (usize, usize)) -> Var {
    Var::from_tensor(&Tensor::from_slice(values, shape, &Device::Cpu).unwrap()).unwrap()
}

fn constant(values: &[f32], shape: (usize, usize)) -> Tensor {
    Tensor::from_slice(values, shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// candle back-propagates the right operand of an `add` first, so `early` is where a shared
/// variable's first gradient comes from and `late` what is added to it afterwards.
fn early_then_late(late: Tensor, early: Tensor) -> Tensor {
    late.add(&early).unwrap()
}

#[test]
fn two_variables_handed_one_gradient_tensor_are_summed_apart() {
    // loss = Σ a·c2 + Σ a·c3 + Σ (a + b)·c1: `a + b` hands one gradient tensor (c1) to both a
    // and b first; a then receives c2 and c3. d/da = c1 + c2 + c3, d/db = c1.
    let a = var(&[1.0, 2.0, 3.0, 4.0], (2, 2));
    let b = var(&[5.0, 6.0, 7.0, 8.0], (2, 2));
    let c1 = constant(&[1.0, 2.0, 3.0, 4.0], (2, 2));
    let c2 = constant(&[10.0, 20.0, 30.0, 40.0], (2, 2));
    let c3 = constant(&[100.0, 200.0, 300.0, 400.0], (2, 2));
    let (at, bt) = (a.as_tensor(), b.as_tensor());
    let late = (at * &c2)
        .unwrap()
        .sum_all()
        .unwrap()
        .add(&(at * &c3).unwrap().sum_all().unwrap())
        .unwrap();
    let early = ((at + bt).unwrap() * &c1).unwrap().sum_all().unwrap();
    let grads = early_then_late(late, early).backward().unwrap();
    assert_eq!(values(grads.get(at).unwrap()), [111.0, 222.0, 333.0, 444.0]);
    assert_eq!(values(grads.get(bt).unwrap()), [1.0, 2.0, 3.0, 4.0]);
}

#[test]
fn a_weight_used_at_several_steps_gets_the_sum_of_its_transposed_gradients() {
    // y_t = x_t · wᵀ for three steps, loss = Σ_t Σ y_t·g_t, so dL/dw = Σ_t g_tᵀ · x_t. w is
    // 40 × 35 so the blocked transpose has full and partial blocks.
    let (out, inp, rows) = (40, 35, 3);
    let w: Vec<f32> = (0..out * inp)
        .map(|i| (i % 13) as f32 * 0.5 - 3.0)
        .collect();
    let w = var(&w, (out, inp));
    let mut loss = Tensor::zeros((), candle::DType::F32, &Device::Cpu).unwrap();
    let mut want = vec![0f32; out * inp];
    for t in 0..3 {
        let x: Vec<f32> = (0..rows * inp)
            .map(|i| ((i * 7 + t * 3) % 11) as f32 - 5.0)
            .collect();
        let g: Vec<f32> = (0..rows * out)
            .map(|i| ((i * 5 + t) % 9) as f32 - 4.0)
            .collect();
        for o in 0..out {
            for k in 0..inp {
                for r in 0..rows {
                    want[o * inp + k] += g[r * out + o] * x[r * inp + k];
                }
            }
        }
        let y = constant(&x, (rows, inp))
            .matmul(&w.as_tensor().t().unwrap())
            .unwrap();
        let step = (y * constant(&g, (rows, out))).unwrap().sum_all().unwrap();
        loss = (loss + step).unwrap();
    }
    let grads = loss.backward().unwrap();
    let got = grads.get(w.as_tensor()).unwrap();
    assert!(got.is_contiguous());
    // Small integers: every product and sum is exact in f32.
    assert_eq!(values(got), want);
}

#[test]
fn a_gradient_that_is_a_view_of_another_variables_is_not_written_through() {
    // loss = Σ a·c2 + Σ (reshape(a) + q)·c1: `+` hands c1 to q and to the reshape, whose
    // backward gives a a reshaped view of that same memory; a then receives c2.
    let a = var(&[1.0, 2.0, 3.0, 4.0], (2, 2));
    let q = Var::from_tensor(&Tensor::new(&[9f32, 9.0, 9.0, 9.0], &Device::Cpu).unwrap()).unwrap();
    let (at, qt) = (a.as_tensor(), q.as_tensor());
    let c1 = Tensor::new(&[1f32, 2.0, 3.0, 4.0], &Device::Cpu).unwrap();
    let c2 = constant(&[10.0, 20.0, 30.0, 40.0], (2, 2));
    let late = (at * &c2).unwrap().sum_all().unwrap();
    let early = ((at.reshape(4).unwrap() + qt).unwrap() * &c1)
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = early_then_late(late, early).backward().unwrap();
    assert_eq!(values(grads.get(at).unwrap()), [11.0, 22.0, 33.0, 44.0]);
    assert_eq!(values(grads.get(qt).unwrap()), [1.0, 2.0, 3.0, 4.0]);
}
