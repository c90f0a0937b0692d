//! Special functions in `f32` written so that loops over them vectorise (no library
//! calls, both branches computed and one selected): `eˣ`, `erf` and `tanh`, with an
//! `f64` reference `erf` to test against. GELU, SiLU and softmax are built on them.

/// `2/√π`.
const TWO_OVER_SQRT_PI: f32 = std::f32::consts::FRAC_2_SQRT_PI;
/// `eˣ` in `f32` without a library call, so loops over it vectorise.
///
/// Range reduction: `x = n·ln2 + r` with `n` the nearest integer to `x/ln2`
/// (found by the add-and-subtract-1.5·2²³ rounding trick, which needs no
/// rounding or conversion instruction) and `|r| ≤ ln2/2`, taken in two parts of `ln2` so the
/// reduction stays exact. `eʳ` is its Taylor polynomial to degree 7
/// (truncation below 6e-9 relative), and `2ⁿ` is built from its exponent bits.
/// Relative error stays within a few ulps over the whole normal range;
/// `exp(-inf) = 0`, results below about 1.2e-38 (`x < -87.33`) flush to 0,
/// and `x > 88.72` gives `inf`.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³
    const LO: f32 = -87.33;
    // Above 88.72 the true result overflows; clamping a little higher lets the
    // final product overflow to inf by itself.
    const HI: f32 = 89.0;
    // Plain selects (not `clamp`/`max`) keep NaN as NaN and compile to masks.
    let xc = if x < LO { LO } else { x };
    let xc = if xc > HI { HI } else { xc };
    // kf's low mantissa bits hold n itself (no float-to-int conversion).
    let kf = xc * LOG2E + ROUND;
    let n = kf - ROUND;
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2ⁿ as 2^⌊n/2⌋ · 2^⌈n/2⌉, so both ends (n = -126 and n = 129) stay in range.
    let ni = (kf.to_bits() as i32) - 0x4B40_0000;
    let half = ni >> 1;
    let s1 = f32::from_bits(((half + 127) as u32) << 23);
    let s2 = f32::from_bits(((ni - half + 127) as u32) << 23);
    let y = p * s1 * s2;
    // Below LO the result flushes to +0 by masking its bits (NaN passes).
    let keep = (x >= LO || x.is_nan()) as u32;
    f32::from_bits(y.to_bits() & keep.wrapping_neg())
}

/// The error function, accurate to about 1e-7 absolute everywhere and a few
/// ulps relative near zero.
///
/// Near zero (`|x| < 0.5`) it sums the Maclaurin series
/// `erf x = 2/√π · Σ (-1)ⁿ x²ⁿ⁺¹ / (n!(2n+1))` to seven terms (truncation below
/// 1e-9 relative), which keeps the relative error small where `erf x ≈ x`.
/// Further out it uses `1 - erfc |x|` with the Chebyshev-fitted form
/// `erfc z ≈ t·exp(-z² + P(t))`, `t = 1/(1 + z/2)`, from Numerical Recipes
/// (relative error of `erfc` below 1.2e-7).
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let ax = x.abs();
    // Both branches are computed and one is selected, so loops over erf vectorise.
    let z = x * x;
    let series = TWO_OVER_SQRT_PI
        * x
        * (1.0
            + z * (-1.0 / 3.0
                + z * (1.0 / 10.0
                    + z * (-1.0 / 42.0
                        + z * (1.0 / 216.0 + z * (-1.0 / 1320.0 + z * (1.0 / 9360.0)))))));
    let t = 1.0 / (1.0 + 0.5 * ax);
    let p = -1.265_512_2
        + t * (1.000_023_7
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_204
                                + t * (1.488_515_9 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    // For |x| ≥ 9 the exponent is below -81 and erfc underflows to 0.
    let erfc = t * exp(-ax * ax + p);
    let tail = (1.0 - erfc).copysign(x);
    if ax < 0.5 {
        series
    } else {
        tail
    }
}

/// `tanh u = 1 - 2/(e²ᵘ + 1)`, through [`exp`] (absolute error about 1e-7,
/// which is what GELU's `1 + tanh` needs). Saturates cleanly to ±1.
#[inline(always)]
pub fn tanh(u: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * u) + 1.0)
}

/// Reference `erf` in `f64`: the Maclaurin series for `|x| < 3` (terms until
/// they stop mattering), the continued fraction of `erfc` beyond.
pub fn erf_naive(x: f64) -> f64 {
    let ax = x.abs();
    let v = if ax < 3.0 {
        let mut term = ax; // x^(2n+1)/n!
        let mut sum = 0.0;
        let mut n = 0.0;
        loop {
            let add = term / (2.0 * n + 1.0);
            sum += add;
            if add.abs() <= 1e-18 * sum.abs() {
                break;
            }
            n += 1.0;
            term *= -ax * ax / n;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        let mut f = ax;
        for n in (1..=80).rev() {
            f = ax + (n as f64 / 2.0) / f;
        }
        1.0 - (-ax * ax).exp() / (std::f64::consts::PI.sqrt() * f)
    };
    v.copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_f64_over_the_finite_range() {
        let mut worst = 0.0f64;
        for i in -870_000..=887_000 {
            let x = i as f32 * 1e-4;
            let want = (x as f64).exp();
            let got = exp(x) as f64;
            if want > 1.2e-38 {
                worst = worst.max(((got - want) / want).abs());
            }
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(89.0), f32::INFINITY);
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn erf_matches_reference_over_the_line() {
        // Known values first, so the reference itself is anchored.
        assert!((erf_naive(1.0) - 0.842_700_792_949_714_9).abs() < 1e-14);
        assert!((erf_naive(3.5) - 0.999_999_256_901_627_7).abs() < 1e-14);
        let mut worst_abs = 0.0f64;
        let mut worst_rel_small = 0.0f64;
        for i in -60_000..=60_000 {
            let x = i as f32 * 1e-4;
            let got = erf(x) as f64;
            let want = erf_naive(x as f64);
            worst_abs = worst_abs.max((got - want).abs());
            if x.abs() < 0.5 && x != 0.0 {
                worst_rel_small = worst_rel_small.max(((got - want) / want).abs());
            }
        }
        assert!(worst_abs < 2e-7, "worst absolute error {worst_abs}");
        assert!(
            worst_rel_small < 5e-7,
            "worst relative error near 0 {worst_rel_small}"
        );
        for x in [1e-30f32, 1e-8, 9.5, 40.0] {
            let want = erf_naive(x as f64);
            assert!(((erf(x) as f64 - want) / want).abs() < 2e-7, "x={x}");
            assert_eq!(erf(-x), -erf(x));
        }
    }
}
