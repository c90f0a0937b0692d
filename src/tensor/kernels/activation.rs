//! Elementwise activations and their derivatives: GELU with the exact Gaussian
//! CDF (`x·Φ(x)`, via [`erf`]), GELU with the tanh approximation, and SiLU
//! (`x·σ(x)`, the activation of the diffusion timestep embedding).
//!
//! Slice kernels read `x` and write `y` of the same length; the backward
//! kernels read `x` and `dy` and write `dx = dy ⊙ f'(x)`. Large slices are
//! split into fixed chunks over rayon; each value depends only on its input,
//! so the bits never depend on the thread count.

use super::for_each_chunk;
use super::special::{erf, erf_naive, exp, tanh};

/// `1/√(2π)`, the standard normal density at 0.
const INV_SQRT_2PI: f32 = 0.398_942_3;
/// `√(2/π)`, the scale inside the tanh approximation of GELU.
const SQRT_2_OVER_PI: f32 = 0.797_884_6;
/// The cubic coefficient of the tanh approximation of GELU.
const GELU_TANH_CUBIC: f32 = 0.044_715;

#[inline(always)]
fn gelu_erf_one(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline(always)]
fn gelu_erf_grad(x: f32) -> f32 {
    let cdf = 0.5 * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2));
    cdf + x * INV_SQRT_2PI * exp(-0.5 * x * x)
}

/// [`gelu_erf_one`] and [`gelu_erf_grad`] at once, sharing the `erf`; the
/// same operations in the same order, so the same bits as the two apart.
#[inline(always)]
fn gelu_erf_both(x: f32) -> (f32, f32) {
    let e = erf(x * std::f32::consts::FRAC_1_SQRT_2);
    let y = 0.5 * x * (1.0 + e);
    let cdf = 0.5 * (1.0 + e);
    (y, cdf + x * INV_SQRT_2PI * exp(-0.5 * x * x))
}

#[inline(always)]
fn gelu_tanh_one(x: f32) -> f32 {
    let u = SQRT_2_OVER_PI * (x + GELU_TANH_CUBIC * x * x * x);
    0.5 * x * (1.0 + tanh(u))
}

#[inline(always)]
fn gelu_tanh_grad(x: f32) -> f32 {
    let u = SQRT_2_OVER_PI * (x + GELU_TANH_CUBIC * x * x * x);
    let t = tanh(u);
    let du = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_TANH_CUBIC * x * x);
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du
}

/// [`gelu_tanh_one`] and [`gelu_tanh_grad`] at once, sharing the `tanh`.
#[inline(always)]
fn gelu_tanh_both(x: f32) -> (f32, f32) {
    let u = SQRT_2_OVER_PI * (x + GELU_TANH_CUBIC * x * x * x);
    let t = tanh(u);
    let du = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_TANH_CUBIC * x * x);
    let y = 0.5 * x * (1.0 + t);
    (y, 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[inline(always)]
fn silu_one(x: f32) -> f32 {
    x * sigmoid(x)
}

#[inline(always)]
fn silu_grad(x: f32) -> f32 {
    let s = sigmoid(x);
    s * (1.0 + x * (1.0 - s))
}

/// [`silu_one`] and [`silu_grad`] at once, sharing the sigmoid.
#[inline(always)]
fn silu_both(x: f32) -> (f32, f32) {
    let s = sigmoid(x);
    (x * s, s * (1.0 + x * (1.0 - s)))
}

/// Whether the AVX2 loops may run (detected once by std, then a cached load).
#[inline]
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Generates, for one activation with scalar value `$one` and derivative `$grad`,
/// the public forward slice kernel `$fwd` and backward slice kernel `$bwd`.
///
/// Each kernel has a plain loop and the same loop compiled for AVX2 (8 lanes
/// instead of SSE2's 4), both calling `$one`/`$grad` directly. They are written
/// per activation rather than once over a generic `impl Fn(f32) -> f32`: a fn
/// item passed that way reached the loop through the `Fn::call` shim, which
/// LLVM did not inline into the `#[target_feature]` function, so every element
/// paid a scalar call and nothing was vectorised. No fused multiply-adds are
/// formed (Rust never contracts `a * b + c`), so every lane computes exactly
/// what the scalar function computes: same bits on any machine and for any
/// thread count (`simd_paths_match_scalar_functions_bit_for_bit` checks it).
macro_rules! activation_kernels {
    (
        $fwd:ident, $bwd:ident, $both_slice:ident,
        $one:ident, $grad:ident, $both:ident,
        $fwd_doc:literal, $bwd_doc:literal, $both_doc:literal
    ) => {
        #[doc = $fwd_doc]
        pub fn $fwd(x: &[f32], y: &mut [f32]) {
            #[inline(always)]
            fn plain(x: &[f32], y: &mut [f32]) {
                for (o, &v) in y.iter_mut().zip(x) {
                    *o = $one(v);
                }
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            unsafe fn avx2(x: &[f32], y: &mut [f32]) {
                plain(x, y)
            }
            assert_eq!(
                x.len(),
                y.len(),
                "{}: input of {} values, output of {}",
                stringify!($fwd),
                x.len(),
                y.len()
            );
            let avx2_ok = has_avx2();
            for_each_chunk(y, |off, ys| {
                let xs = &x[off..off + ys.len()];
                #[cfg(target_arch = "x86_64")]
                if avx2_ok {
                    // SAFETY: AVX2 was detected at run time.
                    return unsafe { avx2(xs, ys) };
                }
                let _ = avx2_ok;
                plain(xs, ys)
            });
        }

        #[doc = $bwd_doc]
        pub fn $bwd(x: &[f32], dy: &[f32], dx: &mut [f32]) {
            // One pass over three slices: the derivative and the product with
            // `dy` stay in registers.
            #[inline(always)]
            fn plain(x: &[f32], dy: &[f32], dx: &mut [f32]) {
                for ((o, &v), &d) in dx.iter_mut().zip(x).zip(dy) {
                    *o = d * $grad(v);
                }
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            unsafe fn avx2(x: &[f32], dy: &[f32], dx: &mut [f32]) {
                plain(x, dy, dx)
            }
            assert!(
                x.len() == dy.len() && x.len() == dx.len(),
                "{}: x of {} values, dy of {}, dx of {}",
                stringify!($bwd),
                x.len(),
                dy.len(),
                dx.len()
            );
            let avx2_ok = has_avx2();
            for_each_chunk(dx, |off, gs| {
                let n = gs.len();
                let (xs, ds) = (&x[off..off + n], &dy[off..off + n]);
                #[cfg(target_arch = "x86_64")]
                if avx2_ok {
                    // SAFETY: AVX2 was detected at run time.
                    return unsafe { avx2(xs, ds, gs) };
                }
                let _ = avx2_ok;
                plain(xs, ds, gs)
            });
        }

        #[doc = $both_doc]
        pub fn $both_slice(x: &[f32], y: &mut [f32], dydx: &mut [f32]) {
            #[inline(always)]
            fn plain(x: &[f32], y: &mut [f32], dydx: &mut [f32]) {
                for ((o, g), &v) in y.iter_mut().zip(dydx.iter_mut()).zip(x) {
                    (*o, *g) = $both(v);
                }
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            unsafe fn avx2(x: &[f32], y: &mut [f32], dydx: &mut [f32]) {
                plain(x, y, dydx)
            }
            assert!(
                x.len() == y.len() && x.len() == dydx.len(),
                "{}: x of {} values, y of {}, dydx of {}",
                stringify!($both_slice),
                x.len(),
                y.len(),
                dydx.len()
            );
            let avx2_ok = has_avx2();
            // The derivative buffer is split into the same chunks as `y`, so each
            // task owns its piece of both outputs.
            let dydx = SyncPtr(dydx.as_mut_ptr());
            for_each_chunk(y, |off, ys| {
                let n = ys.len();
                // SAFETY: `for_each_chunk` hands out disjoint `off..off + n` ranges
                // of `y`, and `dydx` has the same length, so these ranges of `dydx`
                // are disjoint too and each is written by one task only.
                let gs = unsafe { std::slice::from_raw_parts_mut(dydx.get().add(off), n) };
                let xs = &x[off..off + n];
                #[cfg(target_arch = "x86_64")]
                if avx2_ok {
                    // SAFETY: AVX2 was detected at run time.
                    return unsafe { avx2(xs, ys, gs) };
                }
                let _ = avx2_ok;
                plain(xs, ys, gs)
            });
        }
    };
}

/// A raw pointer that may be shared across the rayon tasks of one kernel, each
/// of which writes a disjoint range through it.
#[derive(Clone, Copy)]
struct SyncPtr(*mut f32);
// SAFETY: only used for disjoint writes, see the call site.
unsafe impl Send for SyncPtr {}
// SAFETY: as above.
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// The pointer (a method, so closures capture the whole `SyncPtr`).
    fn get(self) -> *mut f32 {
        self.0
    }
}

activation_kernels!(
    gelu_erf_slice,
    gelu_erf_backward_slice,
    gelu_erf_with_grad_slice,
    gelu_erf_one,
    gelu_erf_grad,
    gelu_erf_both,
    "`y = x·Φ(x)` elementwise (GELU, erf form).",
    "`dx = dy · (Φ(x) + x·φ(x))` elementwise.",
    "`y = x·Φ(x)` and `dydx = Φ(x) + x·φ(x)` elementwise, one `erf` for both \
     (what training wants: the backward is then a product)."
);

activation_kernels!(
    gelu_tanh_slice,
    gelu_tanh_backward_slice,
    gelu_tanh_with_grad_slice,
    gelu_tanh_one,
    gelu_tanh_grad,
    gelu_tanh_both,
    "`y = x/2 · (1 + tanh(√(2/π)(x + 0.044715x³)))` elementwise.",
    "Derivative of [`gelu_tanh_slice`] times `dy`, elementwise.",
    "[`gelu_tanh_slice`] and its derivative `dydx` elementwise, one `tanh` for both."
);

activation_kernels!(
    silu_slice,
    silu_backward_slice,
    silu_with_grad_slice,
    silu_one,
    silu_grad,
    silu_both,
    "`y = x·σ(x)` elementwise (SiLU).",
    "`dx = dy · σ(x)(1 + x(1 - σ(x)))` elementwise.",
    "`y = x·σ(x)` and `dydx = σ(x)(1 + x(1 - σ(x)))` elementwise, one `σ` for both."
);

/// Reference GELU (erf form) in `f64`.
pub fn gelu_erf_naive(x: f64) -> f64 {
    0.5 * x * (1.0 + erf_naive(x / 2f64.sqrt()))
}

/// Reference GELU (tanh form) in `f64`.
pub fn gelu_tanh_naive(x: f64) -> f64 {
    let k = (2.0 / std::f64::consts::PI).sqrt();
    0.5 * x * (1.0 + (k * (x + 0.044715 * x * x * x)).tanh())
}

/// Reference SiLU in `f64`.
pub fn silu_naive(x: f64) -> f64 {
    x / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::super::check::{assert_close, finite_diff};
    use super::*;
    use crate::tensor::SeededRng;

    type Case = (
        &'static str,
        fn(&[f32], &mut [f32]),
        fn(&[f32], &[f32], &mut [f32]),
        fn(f64) -> f64,
    );

    const CASES: [Case; 3] = [
        (
            "gelu_erf",
            gelu_erf_slice,
            gelu_erf_backward_slice,
            gelu_erf_naive,
        ),
        (
            "gelu_tanh",
            gelu_tanh_slice,
            gelu_tanh_backward_slice,
            gelu_tanh_naive,
        ),
        ("silu", silu_slice, silu_backward_slice, silu_naive),
    ];

    #[test]
    fn forward_matches_naive_and_backward_matches_finite_differences() {
        let mut rng = SeededRng::new(31);
        for n in [1usize, 7, 33, 129] {
            let x: Vec<f32> = rng.normal_vec(n).iter().map(|v| v * 3.0).collect();
            let dy = rng.normal_vec(n);
            for (name, fwd, bwd, naive) in CASES {
                let mut y = vec![0.0; n];
                fwd(&x, &mut y);
                let want: Vec<f64> = x.iter().map(|&v| naive(v as f64)).collect();
                assert_close(&y, &want, 1e-6, 1e-6, name);
                let mut dx = vec![0.0; n];
                bwd(&x, &dy, &mut dx);
                let fd = finite_diff(&x, &dy, |xs| xs.iter().map(|&v| naive(v)).collect());
                assert_close(&dx, &fd, 1e-5, 1e-5, &format!("{name} backward"));
            }
        }
    }

    /// Inputs for the bit-for-bit test: a fine grid over the interesting range,
    /// wide random values, tiny and huge magnitudes, and the special values.
    fn bit_test_inputs() -> Vec<f32> {
        let mut x: Vec<f32> = (-200_000..=200_000).map(|i| i as f32 * 1e-4).collect();
        let mut rng = SeededRng::new(5);
        x.extend(rng.normal_vec(50_001).iter().map(|v| v * 12.0));
        x.extend([
            0.0,
            -0.0,
            1e-30,
            -1e-30,
            1e-40,
            90.0,
            -90.0,
            1e30,
            -1e30,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ]);
        x
    }

    #[test]
    fn simd_paths_match_scalar_functions_bit_for_bit() {
        use std::hint::black_box;
        let x = bit_test_inputs();
        let dy: Vec<f32> = SeededRng::new(6).normal_vec(x.len());
        type Kernel = (
            &'static str,
            fn(&[f32], &mut [f32]),
            fn(&[f32], &[f32], &mut [f32]),
            fn(&[f32], &mut [f32], &mut [f32]),
            fn(f32) -> f32,
            fn(f32) -> f32,
        );
        let kernels: [Kernel; 3] = [
            (
                "gelu_erf",
                gelu_erf_slice,
                gelu_erf_backward_slice,
                gelu_erf_with_grad_slice,
                gelu_erf_one,
                gelu_erf_grad,
            ),
            (
                "gelu_tanh",
                gelu_tanh_slice,
                gelu_tanh_backward_slice,
                gelu_tanh_with_grad_slice,
                gelu_tanh_one,
                gelu_tanh_grad,
            ),
            (
                "silu",
                silu_slice,
                silu_backward_slice,
                silu_with_grad_slice,
                silu_one,
                silu_grad,
            ),
        ];
        let same = |a: f32, b: f32| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan());
        for (name, fwd, bwd, both, one, grad) in kernels {
            // The reference calls the scalar function one element at a time through
            // black_box, so it cannot be vectorised.
            let (one, grad) = (black_box(one), black_box(grad));
            let mut y = vec![0.0; x.len()];
            let mut dx = vec![0.0; x.len()];
            fwd(&x, &mut y);
            bwd(&x, &dy, &mut dx);
            let mut y2 = vec![0.0; x.len()];
            let mut g2 = vec![0.0; x.len()];
            both(&x, &mut y2, &mut g2);
            for i in 0..x.len() {
                let want = one(black_box(x[i]));
                assert!(same(y[i], want), "{name}({}) = {} vs {want}", x[i], y[i]);
                assert!(same(y2[i], want), "{name} fused value at {}", x[i]);
                let g = grad(black_box(x[i]));
                assert!(same(g2[i], g), "{name} fused derivative at {}", x[i]);
                let want = dy[i] * g;
                assert!(same(dx[i], want), "{name}'({}): {} vs {want}", x[i], dx[i]);
            }
            // Odd lengths and offsets exercise the loops' remainders.
            for n in [1usize, 3, 8, 13, 31] {
                let mut y = vec![0.0; n];
                fwd(&x[7..7 + n], &mut y);
                for (j, &v) in y.iter().enumerate() {
                    assert!(same(v, one(black_box(x[7 + j]))), "{name} len {n}");
                }
            }
        }
    }

    #[test]
    fn large_inputs_saturate_without_nan_and_match_across_threads() {
        let x: Vec<f32> = (0..100_000).map(|i| (i as f32 - 50_000.0) * 0.01).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut y = vec![0.0; x.len()];
            let mut dx = vec![0.0; x.len()];
            pool.install(|| {
                silu_slice(&x, &mut y);
                gelu_erf_backward_slice(&x, &vec![1.0; x.len()], &mut dx);
            });
            (y, dx)
        };
        let (y1, d1) = run(1);
        let (y2, d2) = run(2);
        assert_eq!(y1, y2);
        assert_eq!(d1, d2);
        assert!(y1.iter().chain(&d1).all(|v| v.is_finite()));
        assert_eq!(y1[0], -0.0);
        assert!((d1[0]).abs() < 1e-30 && (d1[99_999] - 1.0).abs() < 1e-6);
    }
}
