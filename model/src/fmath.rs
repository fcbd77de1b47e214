//! `exp` and `tanh` for the ground law, written so that the compiler can vectorise them.
//!
//! The friction law of paper eq. (7) needs four exponentials per foot (a `tanh` and a Stribeck
//! `exp` on each tangential axis), at every RK4 stage: 1280 per plant tick at 20 sub-steps. libm's
//! calls cannot be vectorised and cost more than the rest of the rate function together, so the
//! ground kernel uses these instead:
//!
//! - [`exp`]: range reduction `x = k ln 2 + r`, `|r| <= ln 2 / 2`, with `ln 2` split in two
//!   (fdlibm's `ln2_hi`/`ln2_lo`, so `k ln2_hi` is exact), the degree-13 Taylor polynomial of
//!   `e^r` (truncation below 4.2e-18 relative), and `2^k` built from its bits. Branch-free; the
//!   rounding of `x / ln 2` uses the `1.5 * 2^52` trick instead of a libm call. Within 2 ulp of
//!   libm's `exp` over the range used here (tested); arguments are clamped to `[-708, 708]`.
//! - [`tanh`]: `sgn(x) (1 - e) / (1 + e)` with `e = exp(-2 |x|)`, `|x|` clamped at 20 (where
//!   `tanh = 1` to the last bit). The absolute error stays under 2.3e-16 everywhere (near 0 the
//!   cancellation in `1 - e` costs relative accuracy, not absolute), i.e. under 1e-14 N of
//!   friction at any load this robot sees; for `|x| > 0.5` it is within a few ulp.
//!
//! No FMA is used (no target features), so the results are the same on every IEEE-754 target.
//!
//! [`avx2_available`] is the one CPU check the plant and the estimator use to pick their AVX2
//! builds (wider vectors, still no FMA, so the same bits).

/// Whether this CPU runs AVX2 code (always `false` off x86-64). The plant's tick and the
/// estimator's covariance downdate have AVX2 builds of the same arithmetic, chosen by this once
/// at construction.
pub fn avx2_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `1.5 * 2^52`: adding and subtracting it rounds a double of magnitude below 2^51 to an integer
/// (ties to even, in the default rounding mode), and leaves that integer in the low mantissa bits.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
const LOG2_E: f64 = core::f64::consts::LOG2_E;
/// fdlibm `ln2_hi` (6.93147180369123816490e-01): ln 2 with the low 32 mantissa bits zero, so
/// `k * LN2_HI` is exact for |k| < 2^20.
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
/// fdlibm `ln2_lo` (1.90821492927058770002e-10): ln 2 - LN2_HI.
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
/// Clamp of the argument of [`exp`]: `2^k` stays a normal number.
const EXP_MAX_ARG: f64 = 708.0;
/// Clamp of `|x|` in [`tanh`]: `1 - tanh(20) < 2^-57`.
const TANH_MAX_ARG: f64 = 20.0;

/// `e^x` for `x` in `[-708, 708]` (clamped outside), within 2 ulp of libm. See the module docs.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    let x = x.clamp(-EXP_MAX_ARG, EXP_MAX_ARG);
    let t = x * LOG2_E + ROUND_MAGIC;
    let k = t - ROUND_MAGIC;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    // e^r = 1 + r + r^2/2! + ... + r^13/13!, Horner.
    let mut p = 1.0 / 6_227_020_800.0;
    p = p * r + 1.0 / 479_001_600.0;
    p = p * r + 1.0 / 39_916_800.0;
    p = p * r + 1.0 / 3_628_800.0;
    p = p * r + 1.0 / 362_880.0;
    p = p * r + 1.0 / 40_320.0;
    p = p * r + 1.0 / 5_040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    // k sits in the low mantissa bits of t (two's complement): 2^k = (k + 1023) << 52.
    let k_bits = t.to_bits().wrapping_sub(ROUND_MAGIC.to_bits());
    p * f64::from_bits(k_bits.wrapping_add(1023) << 52)
}

/// [`exp`] of every element, in place: a plain loop the compiler vectorises. Each element gets
/// exactly the bits of the scalar [`exp`].
#[inline(always)]
pub fn exp_in_place<const N: usize>(x: &mut [f64; N]) {
    for v in x.iter_mut() {
        *v = exp(*v);
    }
}

/// `tanh(x)` through one [`exp`]. See the module docs for the error.
#[inline(always)]
pub fn tanh(x: f64) -> f64 {
    tanh_from_exp(x, exp(tanh_exp_arg(x)))
}

/// The argument of the exponential in [`tanh`]: `-2 min(|x|, 20)`.
#[inline(always)]
pub fn tanh_exp_arg(x: f64) -> f64 {
    -2.0 * x.abs().min(TANH_MAX_ARG)
}

/// [`tanh`] from `e = exp(tanh_exp_arg(x))`, for callers that batch the exponentials.
#[inline(always)]
pub fn tanh_from_exp(x: f64, e: f64) -> f64 {
    ((1.0 - e) / (1.0 + e)).copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs() / f64::EPSILON
    }

    #[test]
    fn exp_within_two_ulp_of_libm() {
        let mut worst: f64 = 0.0;
        for i in 0..=200_000 {
            let x = -45.0 + 90.0 * (i as f64) / 200_000.0;
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        for &x in &[
            0.0,
            -1e-300,
            1e-20,
            -0.5 * core::f64::consts::LN_2,
            700.0,
            -700.0,
        ] {
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
    }

    #[test]
    fn tanh_matches_libm() {
        for i in 0..=100_000 {
            let x = -25.0 + 50.0 * (i as f64) / 100_000.0;
            let (a, b) = (tanh(x), x.tanh());
            assert!((a - b).abs() <= 2.3e-16, "x {x}: {a} vs {b}");
            if x.abs() > 0.5 {
                assert!(ulps(a, b) <= 4.0, "x {x}: {a} vs {b}");
            }
        }
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(30.0), 1.0);
        assert_eq!(tanh(-30.0), -1.0);
        assert_eq!(tanh(-1e-3), -tanh(1e-3));
    }
}
