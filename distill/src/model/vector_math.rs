//! `exp` and `erf` the compiler can vectorise, and running a kernel compiled for AVX2 + FMA when the CPU
//! has them (issue 15).
//!
//! Why: libm's `expf` is a call per element, so the loops of the fused softmax and GELU
//! (`fused.rs`) that use it stay scalar; `exp` was 6 % of a paper-s training iteration and 12 %
//! of its inference. [`exp`] is only multiplications, additions and bit operations, so a loop
//! of it becomes SIMD — 4 lanes on baseline x86-64, 8 inside [`with_avx2`]. The release
//! binary targets baseline x86-64 (it must run on any lab machine), hence the run-time
//! dispatch. Neither path fuses a multiply and an add (Rust never contracts floating-point
//! operations on its own), so both compute the same bits: where a run executes does not
//! change its numbers.

/// e^x for f32 to within 2 ulp: 0 below −87.3 (where e^x leaves f32's normal range), +∞
/// above 88.7, NaN for NaN.
///
/// Cody–Waite: x = n·ln 2 + r with n = round(x / ln 2) and |r| ≤ ln 2 / 2, ln 2 split in a
/// high part exact in f32 and a low correction; e^r by its Taylor series to r⁷ (truncation
/// below 1.2e-8 relative on that interval); 2ⁿ built in the exponent bits. Rounding to the
/// nearest integer adds and subtracts 1.5·2²³, which needs no float-to-int instruction
/// baseline x86-64 lacks in vector form.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75; // ln 2 to 16 bits: n·LN2_HI is exact for |n| ≤ 128
    const LN2_LO: f32 = 1.428_606_8e-6; // ln 2 − LN2_HI
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³
    let clamped = x.clamp(-87.3, 88.7);
    let shifted = clamped * LOG2_E + ROUND;
    let n_f = shifted - ROUND;
    let r = (clamped - n_f * LN2_HI) - n_f * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r / 5040.0))))));
    // The low bits of `shifted` hold n (−126 ≤ n ≤ 128) offset by 2²²: its bits minus those
    // of ROUND are n. 2ⁿ is applied in two halves, each a normal f32, because 2¹²⁸ is not.
    let n = shifted.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    let half = n >> 1;
    let pow2 = |k: i32| f32::from_bits(((k + 127) << 23) as u32);
    let y = p * pow2(half) * pow2(n - half);
    if x < -87.3 {
        0.0
    } else if x > 88.7 {
        f32::INFINITY
    } else if x.is_nan() {
        x
    } else {
        y
    }
}

/// erf(x) from erfc's Chebyshev fit of Numerical Recipes (Press et al., 2nd ed., §6.2,
/// `erfcc`): fractional error below 1.2e-7 for erfc everywhere, so GELU's ½(1 + erf) is off
/// by at most ~1e-7 absolute. One `exp`, no branch but the sign, so a loop of it vectorises.
#[inline(always)]
pub(crate) fn erf(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -1.265_512_2
        + t * (1.000_023_7
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_204
                                + t * (1.488_515_9 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * exp(-z * z + poly);
    (1.0 - erfc).copysign(x)
}

/// `fn $name(args) -> R`: runs the `#[inline(always)]` function `$kernel` on `args`, compiled
/// for AVX2 and FMA when this CPU has them, else as built. The kernel is inlined into each of
/// the two bodies, so its loops are vectorised for each. (A closure would not do: it is
/// compiled once, outside the AVX2 context.)
macro_rules! with_avx2 {
    ($vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) = $kernel:path) => {
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    $kernel($($arg),*)
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has the features `avx2` is compiled for.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $kernel($($arg),*)
        }
    };
}
pub(crate) use with_avx2;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_two_ulp_of_f64s_over_the_whole_range() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.5 {
            let want = (x as f64).exp();
            let ulp = f64::from(f32::EPSILON) * want;
            worst = worst.max((exp(x) as f64 - want).abs() / ulp);
            x += 0.0137;
        }
        assert!(worst <= 2.0, "{worst} ulp");
        // Around 0, where softmax spends its time, and at the exact points.
        for i in -2000..=2000 {
            let x = i as f32 / 1000.0;
            let want = (x as f64).exp();
            let d = (exp(x) as f64 - want).abs() / want;
            assert!(d < 2.4e-7, "exp({x}): relative error {d}");
        }
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn exp_saturates_like_libm() {
        assert_eq!(exp(-88.0), 0.0);
        assert_eq!(exp(-1e4), 0.0, "a masked logit's weight is exactly 0");
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(89.0), f32::INFINITY);
        assert_eq!(exp(f32::INFINITY), f32::INFINITY);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn erf_is_within_2e_7_of_the_f64_series() {
        // Independent definition: erf's Maclaurin series in f64 (converges fast for |x| ≤ 3).
        let series = |x: f64| {
            let (mut term, mut sum) = (x, x);
            for n in 1..200 {
                term *= -x * x / n as f64;
                sum += term / (2 * n + 1) as f64;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        };
        for i in -300..=300 {
            let x = i as f64 / 100.0;
            let d = (erf(x as f32) as f64 - series(x)).abs();
            assert!(d < 2e-7, "erf({x}): off by {d}");
        }
        assert_eq!(erf(10.0), 1.0);
        assert_eq!(erf(-10.0), -1.0);
    }

    #[test]
    fn the_avx2_path_computes_the_same_bits() {
        #[inline(always)]
        fn kernel(xs: &[f32], out: &mut [f32]) {
            for (y, &x) in out.iter_mut().zip(xs) {
                *y = exp(x) * erf(x * 0.1);
            }
        }
        with_avx2!(fn dispatched(xs: &[f32], out: &mut [f32]) = kernel);
        let xs: Vec<f32> = (0..4099).map(|i| (i as f32 - 2049.0) * 0.0431).collect();
        let (mut plain, mut fast) = (vec![0f32; xs.len()], vec![0f32; xs.len()]);
        kernel(&xs, &mut plain);
        dispatched(&xs, &mut fast);
        assert_eq!(plain, fast);
    }
}
