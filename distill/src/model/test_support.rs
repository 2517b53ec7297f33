//! Helpers the kernel tests share: a loss that weighs every output differently, and the largest
//! difference between two results next to the scale it is judged against.

use candle::Tensor;

/// A loss that weighs every output differently, so every gradient entry differs.
pub(crate) fn weighted_sum(y: &Tensor) -> Tensor {
    let w: Vec<f32> = (0..y.elem_count())
        .map(|i| 0.5 + (i % 7) as f32 * 0.25)
        .collect();
    let w = Tensor::from_vec(w, y.shape(), y.device()).unwrap();
    (y * w).unwrap().sum_all().unwrap()
}

/// `(max |a − b|, max |b|)`: the worst difference and the scale of the reference `b`.
pub(crate) fn worst_and_scale(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let worst = a
        .iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    (worst, b.iter().fold(0f32, |m, v| m.max(v.abs())))
}
