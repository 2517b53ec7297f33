//! The imitation loss every stage and grounding share.

use candle::Tensor;

/// Σ_rows −log softmax(logits)\[target\]. Masked logits (−1e9) get probability 0, so this is
/// cross-entropy over valid candidates only.
pub fn cross_entropy_sum(logits: &Tensor, targets: &Tensor) -> candle::Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, candle::D::Minus1)?;
    let picked = logp.gather(&targets.unsqueeze(1)?, 1)?;
    picked.sum_all()?.neg()
}
