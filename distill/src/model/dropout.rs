//! Dropout with the caller's seeded RNG: candle's CPU dropout draws from an RNG nobody can
//! seed, so runs would not be reproducible.

use candle::{Result, Tensor};
use rand::RngCore;

/// Dropout with a mask drawn from `rng` (inverted: kept values are scaled by 1/(1−p)).
/// Identity, consuming no randomness, when `!train` or `p == 0`.
///
/// The uniforms are drawn in blocks (one `fill_bytes` per 256 of them, not one virtual call
/// each) and made the way `rand`'s `Standard` makes an `f32` — the top 24 bits of a `u32`
/// times 2⁻²⁴ — from the same words `next_u32` would return, so the masks are those of
/// drawing `rng.gen::<f32>()` element by element (a test checks it).
pub(crate) fn dropout(x: &Tensor, p: f32, train: bool, rng: &mut dyn RngCore) -> Result<Tensor> {
    if !train || p <= 0.0 {
        return Ok(x.clone());
    }
    let keep = 1.0 - p;
    let scale = 1.0 / keep;
    const BLOCK: usize = 256;
    let mut bytes = [0u8; BLOCK * 4];
    let n = x.elem_count();
    let mut mask: Vec<f32> = Vec::with_capacity(n);
    while mask.len() < n {
        let words = (n - mask.len()).min(BLOCK);
        rng.fill_bytes(&mut bytes[..words * 4]);
        mask.extend(bytes[..words * 4].chunks_exact(4).map(|w| {
            let u = u32::from_le_bytes([w[0], w[1], w[2], w[3]]);
            let uniform = (u >> 8) as f32 * (1.0 / (1u32 << 24) as f32);
            if uniform < keep {
                scale
            } else {
                0.0
            }
        }));
    }
    let mask = Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?;
    x.mul(&mask)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn dropout_is_seeded_and_inverted() {
        let x = Tensor::ones((4, 256), DType::F32, &Device::Cpu).unwrap();
        let draw = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            dropout(&x, 0.25, true, &mut rng)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
        let d = draw(3);
        assert!(d.iter().all(|&v| v == 0.0 || (v - 4.0 / 3.0).abs() < 1e-6));
        let kept = d.iter().filter(|&&v| v > 0.0).count() as f64 / d.len() as f64;
        assert!((kept - 0.75).abs() < 0.06, "kept {kept}");
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let same = dropout(&x, 0.25, false, &mut rng).unwrap();
        assert_eq!(same.sum_all().unwrap().to_scalar::<f32>().unwrap(), 1024.0);
    }

    #[test]
    fn dropout_drawn_in_blocks_is_dropout_drawn_element_by_element() {
        // 1000 is not a multiple of the block; the draw after it shows the stream continues
        // where element-by-element drawing would leave it.
        let x = Tensor::ones(1000, DType::F32, &Device::Cpu).unwrap();
        let mut blocks = ChaCha8Rng::seed_from_u64(11);
        let got: Vec<f32> = dropout(&x, 0.3, true, &mut blocks)
            .unwrap()
            .to_vec1()
            .unwrap();
        let mut one_by_one = ChaCha8Rng::seed_from_u64(11);
        let keep = 1.0f32 - 0.3;
        let want: Vec<f32> = (0..1000)
            .map(|_| {
                if one_by_one.gen::<f32>() < keep {
                    1.0 / keep
                } else {
                    0.0
                }
            })
            .collect();
        assert_eq!(got, want);
        assert_eq!(blocks.next_u32(), one_by_one.next_u32());
    }
}
