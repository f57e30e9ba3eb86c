//! e^x and erf(x) in f32 as branch-free arithmetic, so that the fused element-wise loops
//! over slices vectorise: glibc's `expf` and the `libm` crate's `erff` (candle's `erf`) are
//! one call per element, which no loop around them can vectorise (in a ViT-Tiny training
//! step `erff` took 9.7 % and `expf` 8 % of the time, BENCHMARKS.md).
//!
//! - [`exp`]: Cody–Waite range reduction x = n·ln 2 + r, |r| ≤ ln 2 / 2, then Cephes' degree-6
//!   polynomial for e^r (`expf.c`, S. L. Moshier) and 2ⁿ built in the exponent bits; within
//!   2 ulp of the correctly rounded value on its whole range.
//! - [`erf`]: Abramowitz & Stegun 7.1.26, erf |x| = 1 − (a₁t + … + a₅t⁵)·e^(−x²) with
//!   t = 1 / (1 + p|x|), absolute error 1.5·10⁻⁷ in exact arithmetic and 6.6·10⁻⁷ measured
//!   in f32 (the alternating polynomial's rounding) — the formula PyTorch's vectorised CPU
//!   `erf` uses (ATen's `Vectorized<float>::erf`), hence its exact GELU too. Absolute, not
//!   relative: near 0 it loses the relative precision `libm` keeps, which GELU's
//!   Φ(x) = (1 + erf(x/√2))/2 never needs.
//! - [`sigmoid`] and [`tanh`] for the LSTM cell (`fused::lstm`): σ(x) = 1 / (1 + e^−x) with
//!   [`exp`]; tanh as Cephes' `tanhf.c` — its odd degree-9 polynomial below |x| = 0.625 and
//!   1 − 2 / (e^2|x| + 1) above, both computed and one selected, so no branch.

/// Compiles the function it wraps three times — for AVX-512 (with AVX2 and FMA), for AVX2
/// and FMA, and for the baseline x86-64 target (SSE2) — and calls the widest one the CPU
/// has (`multiversion`, detected at run time). A release build targets the baseline so that
/// one binary runs on every x86-64 machine (shards on a cluster's mixed nodes), which leaves
/// the element-wise loops 4 lanes wide; the wrapped loops get 16 or 8. The math functions
/// here are `#[inline(always)]` so that each clone computes them at its own width. The
/// results are the same bits on every path: Rust never contracts a·b + c into a fused
/// multiply-add nor reorders a float sum, so wider vectors only compute the same
/// operations side by side. (The matrix products, through `gemm`'s own run-time kernels,
/// may still round differently from one instruction set to another.)
macro_rules! vectorised {
    ($f:item) => {
        #[multiversion::multiversion(targets("x86_64+avx512f+avx512vl+avx512bw+avx512dq+avx2+fma+bmi1+bmi2+lzcnt", "x86_64+avx2+fma+bmi1+bmi2+lzcnt"))]
        $f
    };
}
pub(super) use vectorised;

/// `xs` folded by `f` from `init` as 16 interleaved partial results (element i into partial
/// i mod 16), then the leftover tail and the partials in order: a reduction loop the
/// compiler vectorises, where one running value (a float sum in element order) cannot be.
/// `init` starts every partial and the tail, so it must be `f`'s identity (−∞ for a
/// maximum, 0 for a sum). A maximum is exact in any order; a sum gets a fixed order of its
/// own (the same bits on every run, thread count and vector width).
#[inline(always)]
pub(super) fn lanewise(xs: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [init; 16];
    let chunks = xs.chunks_exact(16);
    let tail = chunks.remainder().iter().fold(init, |a, &v| f(a, v));
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = f(*a, v);
        }
    }
    acc.iter().fold(tail, |a, &v| f(a, v))
}

/// e^x for f32. Inputs below −87.33 give e^−87.33 (≈ 1.2·10⁻³⁸, the smallest normal power
/// the reduction reaches) and above 88.37 give e^88.37 (≈ 2.4·10³⁸), where `f32::exp` goes
/// to denormals and 0 or to +∞; NaN stays NaN. Within 2 ulp of the correctly rounded value
/// between the bounds (tested against f64).
#[inline(always)]
pub(super) fn exp(x: f32) -> f32 {
    /// ln 2 in two parts, ln 2 = LN2_HI + LN2_LO, LN2_HI exact in few bits (Cephes).
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    /// 1.5·2²³: adding it to |v| < 2²² and subtracting it again rounds v to an integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.33, 88.37);
    // t's last mantissa bits hold n: t lies in [2²³, 2²⁴), where one ulp is 1, so n is
    // also the integer distance between t's bits and ROUND's — no float-to-int cast, which
    // (saturating in Rust) would keep the loops around this function from vectorising.
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let ni = t.to_bits() as i32 - ROUND.to_bits() as i32;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = (((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1) * r + 0.5) * r * r + r + 1.0;
    // 2ⁿ: n + 127 in the exponent field (n ∈ [−126, 127] after the clamp).
    p * f32::from_bits(((ni + 127) as u32) << 23)
}

/// Whether the CPU has AVX, for the fused ops' hand-written AVX paths (`layer_norm`, `qkv`):
/// `is_x86_feature_detected!`, a cached load after its first call; false off x86-64.
pub(super) fn has_avx() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// erf(x) for f32 to an absolute error below 10⁻⁶ (Abramowitz & Stegun 7.1.26 with f32
/// rounding: 6.6·10⁻⁷ measured), odd in x; NaN stays NaN.
#[inline(always)]
pub(super) fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = ((((1.061_405_4 * t - 1.453_152_1) * t + 1.421_413_7) * t - 0.284_496_74) * t + 0.254_829_6) * t;
    (1.0 - poly * exp(-a * a)).copysign(x)
}

/// The logistic function σ(x) = 1 / (1 + e^−x) for f32, within 4 ulp where σ(x) ≥ 10⁻³⁰
/// (tested against f64); 0 < σ < 1 never leaves [0, 1], NaN stays NaN.
#[inline(always)]
pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh(x) for f32, within 3 ulp of the correctly rounded value (tested against f64), odd in
/// x and exactly ±1 for |x| ≥ 9.1; NaN stays NaN.
#[inline(always)]
pub(super) fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let z = x * x;
    let small = ((((-5.704_988_7e-3 * z + 2.063_908_8e-2) * z - 5.373_971_6e-2) * z + 0.133_314_42) * z - 0.333_332_8) * z * x + x;
    let large = (1.0 - 2.0 / (exp(2.0 * a) + 1.0)).copysign(x);
    if a < 0.625 { small } else { large }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in units in the last place between two finite f32 of the same sign.
    fn ulps(a: f32, b: f32) -> u32 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    #[test]
    fn exp_is_within_two_ulp_of_the_rounded_value() {
        // A dense sweep of the range plus the points that stress the reduction: integers
        // times ln 2 (r = 0) and halfway between them (|r| = ln 2 / 2).
        let mut xs: Vec<f32> = (0..=400_000).map(|i| -87.33 + 175.7 * i as f32 / 400_000.0).collect();
        xs.extend((-126..=127).flat_map(|n| [n as f32 * std::f32::consts::LN_2, (n as f32 + 0.5) * std::f32::consts::LN_2]).filter(|x| (-87.33..=88.37).contains(x)));
        xs.extend([0.0, -0.0, 1e-30, -1e-30, 1.0, -1.0]);
        let worst = xs.iter().map(|&x| ulps(exp(x), (x as f64).exp() as f32)).max().unwrap();
        assert!(worst <= 2, "exp: {worst} ulp");
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn exp_outside_the_range_and_nan() {
        assert_eq!(exp(-1000.0), exp(-87.33));
        assert!(exp(-1000.0) > 0.0 && exp(-1000.0) < 1.3e-38);
        assert_eq!(exp(1000.0), exp(88.37));
        assert!(exp(1000.0).is_finite() && exp(1000.0) > 2.3e38);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn lanewise_reductions_cover_every_element() {
        // 37 elements: two chunks of 16 and a tail of 5.
        let xs: Vec<f32> = (0..37).map(|i| ((i * 11) % 37) as f32 - 18.0).collect();
        assert_eq!(lanewise(&xs, f32::NEG_INFINITY, f32::max), 18.0);
        assert_eq!(lanewise(&xs, 0.0, |a, b| a + b), xs.iter().sum::<f32>());
        assert_eq!(lanewise(&[], 0.0, |a, b| a + b), 0.0);
        assert_eq!(lanewise(&[2.5], f32::NEG_INFINITY, f32::max), 2.5);
    }

    #[test]
    fn erf_is_within_a_millionth() {
        let worst = (0..=200_000)
            .map(|i| -6.0 + 12.0 * i as f64 / 200_000.0)
            .map(|x| (erf(x as f32) as f64 - candle_core::cpu::erf::erf_f64(x as f32 as f64)).abs())
            .fold(0.0, f64::max);
        assert!(worst <= 1e-6, "erf: absolute error {worst:e}");
        // Odd, bounded, exact in the tails; at 0 the formula's 1 − (a₁ + … + a₅) = 1.8·10⁻⁷.
        assert!(erf(0.0).abs() < 2e-7);
        assert_eq!(erf(-0.7), -erf(0.7));
        assert_eq!(erf(10.0), 1.0);
        assert_eq!(erf(-10.0), -1.0);
        assert!(erf(f32::NAN).is_nan());
    }

    #[test]
    fn sigmoid_and_tanh_are_within_a_few_ulp() {
        let xs: Vec<f32> = (0..=400_000).map(|i| -60.0 + 120.0 * i as f32 / 400_000.0).chain([0.0, -0.0, 1e-30, -1e-30, 0.625, -0.625, 0.624_999_94]).collect();
        let sig = xs.iter().filter(|&&x| x > -69.0).map(|&x| ulps(sigmoid(x), (1.0 / (1.0 + (-(x as f64)).exp())) as f32)).max().unwrap();
        assert!(sig <= 4, "sigmoid: {sig} ulp");
        // tanh's sign is x's, so compare magnitudes (ulps wants one sign).
        let th = xs.iter().map(|&x| ulps(tanh(x).abs(), (x as f64).tanh().abs() as f32)).max().unwrap();
        assert!(th <= 3, "tanh: {th} ulp");
        assert_eq!(tanh(-0.3), -tanh(0.3));
        assert_eq!((tanh(9.1), tanh(-9.1), tanh(500.0)), (1.0, -1.0, 1.0));
        assert_eq!((sigmoid(0.0), sigmoid(200.0)), (0.5, 1.0));
        assert!(sigmoid(-200.0) >= 0.0 && sigmoid(-200.0) < 1e-37);
        assert!(sigmoid(f32::NAN).is_nan() && tanh(f32::NAN).is_nan());
    }
}
