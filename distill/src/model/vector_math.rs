//! `exp` and `erf` the compiler can vectorise, reductions it can vectorise without changing
//! their order, and running a kernel compiled for AVX2 + FMA when the CPU has them (issue 15).
//!
//! Why: libm's `expf` is a call per element, so the loops of the fused softmax and GELU
//! (`fused.rs`) that use it stay scalar; `exp` was 6 % of a paper-s training iteration and 12 %
//! of its inference. [`exp_lanes`] is only multiplications, additions and bit operations, so a loop
//! of it becomes SIMD — 4 lanes on baseline x86-64, 8 inside [`with_avx2`]. The release
//! binary targets baseline x86-64 (it must run on any lab machine), hence the run-time
//! dispatch. Neither path fuses a multiply and an add (Rust never contracts floating-point
//! operations on its own), so both compute the same bits: where a run executes does not
//! change its numbers.

/// How many elements the block kernels ([`map_blocks`]) evaluate side by side.
///
/// Why: `exp` and `erf` are long chains of dependent multiplications and additions (Horner's
/// rule), so a loop that evaluates one SIMD vector of them at a time waits on each step's
/// latency; GELU ran at ~9 cycles per element that way, 14 % of a paper-s decision step at
/// batch 8. Written over a block, every step of the chain is one loop over the block's
/// lanes, i.e. four independent AVX2 vectors the CPU overlaps (1.7× faster for GELU). Each
/// lane still sees exactly the scalar operations, so a block computes the same bits as one
/// element at a time.
pub(crate) const BLOCK: usize = 32;

/// [`exp_lanes`] of one element: what the tests check, lane by lane being the same.
#[cfg(test)]
fn exp(x: f32) -> f32 {
    exp_lanes([x])[0]
}

/// e^x of every lane, for f32 to within 2 ulp: 0 below −87.3 (where e^x leaves f32's normal
/// range), +∞ above 88.7, NaN for NaN.
///
/// Cody–Waite: x = n·ln 2 + r with n = round(x / ln 2) and |r| ≤ ln 2 / 2, ln 2 split in a
/// high part exact in f32 and a low correction; e^r by its Taylor series to r⁷ (truncation
/// below 1.2e-8 relative on that interval); 2ⁿ built in the exponent bits. Rounding to the
/// nearest integer adds and subtracts 1.5·2²³, which needs no float-to-int instruction
/// baseline x86-64 lacks in vector form.
#[inline(always)]
pub(crate) fn exp_lanes<const N: usize>(x: [f32; N]) -> [f32; N] {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75; // ln 2 to 16 bits: n·LN2_HI is exact for |n| ≤ 128
    const LN2_LO: f32 = 1.428_606_8e-6; // ln 2 − LN2_HI
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³
    let mut shifted = [0f32; N];
    let mut r = [0f32; N];
    for i in 0..N {
        let clamped = x[i].clamp(-87.3, 88.7);
        shifted[i] = clamped * LOG2_E + ROUND;
        let n_f = shifted[i] - ROUND;
        r[i] = (clamped - n_f * LN2_HI) - n_f * LN2_LO;
    }
    let mut p = [0f32; N];
    for i in 0..N {
        p[i] = 1.0 / 720.0 + r[i] / 5040.0;
    }
    horner_lanes(
        &mut p,
        &r,
        &[1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0],
    );
    let mut y = [0f32; N];
    for i in 0..N {
        // The low bits of `shifted` hold n (−126 ≤ n ≤ 128) offset by 2²²: its bits minus
        // those of ROUND are n. 2ⁿ is applied in two halves, each a normal f32, because 2¹²⁸
        // is not.
        let n = shifted[i].to_bits().wrapping_sub(ROUND.to_bits()) as i32;
        let half = n >> 1;
        let pow2 = |k: i32| f32::from_bits(((k + 127) << 23) as u32);
        let v = p[i] * pow2(half) * pow2(n - half);
        y[i] = if x[i] < -87.3 {
            0.0
        } else if x[i] > 88.7 {
            f32::INFINITY
        } else if x[i].is_nan() {
            x[i]
        } else {
            v
        };
    }
    y
}

/// [`erf_lanes`] of one element.
#[cfg(test)]
fn erf(x: f32) -> f32 {
    erf_lanes([x])[0]
}

/// erf(x) of every lane, from erfc's Chebyshev fit of Numerical Recipes (Press et al., 2nd
/// ed., §6.2, `erfcc`): fractional error below 1.2e-7 for erfc everywhere, so GELU's
/// ½(1 + erf) is off by at most ~1e-7 absolute. One `exp`, no branch but the sign, so it
/// vectorises.
#[inline(always)]
pub(crate) fn erf_lanes<const N: usize>(x: [f32; N]) -> [f32; N] {
    let mut t = [0f32; N];
    let mut p = [0.170_872_77f32; N];
    for i in 0..N {
        t[i] = 1.0 / (1.0 + 0.5 * x[i].abs());
    }
    horner_lanes(
        &mut p,
        &t,
        &[
            -0.822_152_23,
            1.488_515_9,
            -1.135_204,
            0.278_868_07,
            -0.186_288_06,
            0.096_784_18,
            0.374_091_96,
            1.000_023_7,
            -1.265_512_2,
        ],
    );
    let mut arg = [0f32; N];
    for i in 0..N {
        let z = x[i].abs();
        arg[i] = -z * z + p[i];
    }
    let e = exp_lanes(arg);
    let mut y = [0f32; N];
    for i in 0..N {
        let erfc = t[i] * e[i];
        y[i] = (1.0 - erfc).copysign(x[i]);
    }
    y
}

/// `p ← c + x·p` for each coefficient in turn (Horner's rule, highest degree first), every
/// step over all lanes before the next.
#[inline(always)]
fn horner_lanes<const N: usize>(p: &mut [f32; N], x: &[f32; N], coefficients: &[f32]) {
    for &c in coefficients {
        for i in 0..N {
            p[i] = c + x[i] * p[i];
        }
    }
}

/// The first [`BLOCK`] elements of `x` (at most that many), padded with zeros: a block
/// kernel's last, partial block ([`push`] is the way back). The kernels loop over blocks
/// themselves instead of taking a closure: a closure is compiled outside [`with_avx2`]'s AVX2
/// context and, as large as a block of GELU, not inlined into it.
#[inline(always)]
pub(crate) fn padded(x: &[f32]) -> [f32; BLOCK] {
    if let Ok(full) = <[f32; BLOCK]>::try_from(x) {
        return full; // a copy of known length: no call to `memcpy`
    }
    let mut lanes = [0f32; BLOCK];
    let n = x.len().min(BLOCK);
    lanes[..n].copy_from_slice(&x[..n]);
    lanes
}

/// Appends the first `n` lanes of `block` (at most [`BLOCK`]) to `out`: the kernels build
/// their outputs in vectors reserved for them, never zero-filled first (a fresh tensor's
/// zero-fill was 3–4 % of a decision step).
#[inline(always)]
pub(crate) fn push(block: &[f32; BLOCK], n: usize, out: &mut Vec<f32>) {
    if n == BLOCK {
        out.extend_from_slice(block); // a copy of known length: no call to `memcpy`
    } else {
        out.extend_from_slice(&block[..n]);
    }
}

/// Partial sums kept by [`sum_by`]: one per lane of two AVX2 vectors.
const SUM_LANES: usize = 16;

/// Σ f(x[j], y[j]) over equally long slices, summed in [`SUM_LANES`] interleaved partial sums
/// that are then added pairwise, and the tail last.
///
/// Why: a plain `iter().sum()` adds in order, a chain the compiler must not reorder, so it
/// runs one scalar addition per ~3 cycles and keeps the whole loop around it scalar (a row's
/// mean and variance made LayerNorm 9 % of a paper-s decision step). The order here is fixed
/// by the code, not by the instruction set, so the SIMD and the plain builds add the same
/// numbers in the same order and agree to the bit.
#[inline(always)]
pub(crate) fn sum_by(x: &[f32], y: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    assert_eq!(x.len(), y.len());
    let mut acc = [0f32; SUM_LANES];
    let (xs, ys) = (x.chunks_exact(SUM_LANES), y.chunks_exact(SUM_LANES));
    let (x_tail, y_tail) = (xs.remainder(), ys.remainder());
    for (a, b) in xs.zip(ys) {
        for l in 0..SUM_LANES {
            acc[l] += f(a[l], b[l]);
        }
    }
    let mut total = add_pairwise(acc);
    for (a, b) in x_tail.iter().zip(y_tail) {
        total += f(*a, *b);
    }
    total
}

/// Σ x.
#[inline(always)]
pub(crate) fn sum(x: &[f32]) -> f32 {
    sum_by(x, x, |a, _| a)
}

/// Σ x·y.
#[inline(always)]
pub(crate) fn dot(x: &[f32], y: &[f32]) -> f32 {
    sum_by(x, y, |a, b| a * b)
}

/// The largest element (−∞ for none; NaN is skipped, as `f32::max` does), in lanes as
/// [`sum_by`] (the maximum is exact, so the order only matters for speed).
#[inline(always)]
pub(crate) fn max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; SUM_LANES];
    let chunks = x.chunks_exact(SUM_LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for l in 0..SUM_LANES {
            acc[l] = acc[l].max(c[l]);
        }
    }
    acc.iter()
        .chain(tail)
        .copied()
        .fold(f32::NEG_INFINITY, f32::max)
}

/// Σ x² in f64 (each square taken in f32, as `f64::from(x * x)`), summed in [`SUM_LANES`]
/// interleaved f64 partial sums, then pairwise, and the tail last.
///
/// Why: the gradient norm of clipping reads every gradient once per iteration (paper-l:
/// 158 M elements), and an in-order f64 sum is one dependent addition per element, ~4 cycles
/// each: 1.75 % of a paper-l training iteration on one thread (perf). In lanes it runs at the
/// speed memory delivers the gradients. The order is fixed by the code, as in [`sum_by`].
pub(crate) fn sum_of_squares_f64(x: &[f32]) -> f64 {
    let mut acc = [0f64; SUM_LANES];
    let chunks = x.chunks_exact(SUM_LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for l in 0..SUM_LANES {
            acc[l] += f64::from(c[l] * c[l]);
        }
    }
    tail.iter()
        .fold(add_pairwise(acc), |total, &v| total + f64::from(v * v))
}

/// The partial sums of [`sum_by`] and [`sum_of_squares_f64`] added pairwise: each lane of the
/// lower half gets its partner in the upper half, halving until one is left.
#[inline(always)]
fn add_pairwise<T: Copy + std::ops::AddAssign>(mut acc: [T; SUM_LANES]) -> T {
    let mut width = SUM_LANES / 2;
    while width > 0 {
        for l in 0..width {
            let upper = acc[l + width];
            acc[l] += upper;
        }
        width /= 2;
    }
    acc[0]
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
    fn sum_of_squares_f64_matches_an_exact_sum() {
        // Squares of small integers are exact in f32 and their sums exact in f64, so any
        // order gives the same total: Σ_{i<n} (i mod 7 − 3)² by hand, over a tail too.
        for n in [0usize, 1, 15, 16, 17, 1000, 4099] {
            let xs: Vec<f32> = (0..n).map(|i| (i % 7) as f32 - 3.0).collect();
            let want: i64 = (0..n).map(|i| ((i % 7) as i64 - 3).pow(2)).sum();
            assert_eq!(sum_of_squares_f64(&xs), want as f64, "n = {n}");
        }
        // Each square is taken in f32 first, as the in-order sum took it.
        let x = 1.0f32 + f32::EPSILON;
        assert_eq!(sum_of_squares_f64(&[x]), f64::from(x * x));
    }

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

    /// A block evaluates each lane exactly as one element alone (so where a tensor's blocks
    /// start cannot change its values), and `padded` / `push` carry partial blocks.
    #[test]
    fn blocks_compute_each_lane_as_one_element_alone() {
        let xs: Vec<f32> = (0..BLOCK).map(|i| (i as f32 - 15.0) * 0.61).collect();
        let block = padded(&xs);
        let (e, f) = (exp_lanes(block), erf_lanes(block));
        for (i, &x) in xs.iter().enumerate() {
            assert_eq!(e[i].to_bits(), exp(x).to_bits(), "exp lane {i}");
            assert_eq!(f[i].to_bits(), erf(x).to_bits(), "erf lane {i}");
        }
        let short = padded(&xs[..5]);
        assert_eq!(&short[..5], &xs[..5]);
        assert!(short[5..].iter().all(|&v| v == 0.0));
        let mut out = vec![7f32];
        push(&block, 5, &mut out);
        push(&block, BLOCK, &mut out);
        assert_eq!(out[0], 7.0);
        assert_eq!(out[1..6], xs[..5]);
        assert_eq!(out[6..], block);
    }

    /// The lane sums against f64 sums of the same numbers (an independent definition), at
    /// lengths around the lane count, and the maximum against a plain fold.
    #[test]
    fn lane_sums_and_the_maximum_match_plain_ones() {
        for n in [0, 1, 15, 16, 17, 33, 768, 1001] {
            let x: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013)
                .collect();
            let y: Vec<f32> = (0..n)
                .map(|i| ((i * 11 % 29) as f32 - 14.0) * 0.07)
                .collect();
            let want_sum: f64 = x.iter().map(|&v| v as f64).sum();
            let want_dot: f64 = x.iter().zip(&y).map(|(&a, &b)| a as f64 * b as f64).sum();
            let scale = 1e-5 * (1.0 + n as f64);
            assert!((sum(&x) as f64 - want_sum).abs() < scale, "sum of {n}");
            assert!((dot(&x, &y) as f64 - want_dot).abs() < scale, "dot of {n}");
            let want_max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(max(&x), want_max, "max of {n}");
        }
        assert_eq!(sum(&[1.0; 40]), 40.0);
        assert_eq!(max(&[1.0, f32::NAN, 3.0]), 3.0);
    }

    #[test]
    fn the_avx2_path_sums_in_the_same_order() {
        #[inline(always)]
        fn kernel(xs: &[f32], out: &mut [f32]) {
            out[0] = sum(xs);
            out[1] = dot(
                xs,
                &xs[1..].iter().chain([&0.5]).copied().collect::<Vec<_>>(),
            );
            out[2] = max(xs);
        }
        with_avx2!(fn dispatched(xs: &[f32], out: &mut [f32]) = kernel);
        // Values of very different sizes, so that another order of additions would round
        // differently.
        let xs: Vec<f32> = (0..1037)
            .map(|i| ((i as f32) * 0.37).sin() * 10f32.powi(i % 7))
            .collect();
        let (mut plain, mut fast) = ([0f32; 3], [0f32; 3]);
        kernel(&xs, &mut plain);
        dispatched(&xs, &mut fast);
        assert_eq!(plain.map(f32::to_bits), fast.map(f32::to_bits));
    }
}
