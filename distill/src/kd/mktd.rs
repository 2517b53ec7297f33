//! MKTD (Sec. 4.3): per-sample transferability weights from the teacher's uncertainty.

use candle::{Result, Tensor, D};

/// γ_n = exp(−β·U_n) with U_n = −log softmax(teacher_logits_n)\[target_n\], the teacher's
/// cross-entropy against the expert action. `teacher_logits` `[B, C]` (masked entries at
/// `MASKED_LOGIT` get probability 0), `targets` `[B]` u32. Returns `[B]`, detached; β = 0 gives
/// exactly 1.
pub fn mktd_gamma(teacher_logits: &Tensor, targets: &Tensor, beta: f64) -> Result<Tensor> {
    let t = teacher_logits.detach();
    if beta == 0.0 {
        return Tensor::ones(t.dim(0)?, t.dtype(), t.device());
    }
    let logp = candle_nn::ops::log_softmax(&t, D::Minus1)?;
    let ce = logp.gather(&targets.unsqueeze(1)?, 1)?.squeeze(1)?.neg()?;
    Ok((ce * (-beta))?.exp()?.detach())
}
