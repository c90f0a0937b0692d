//! Row kernels over the last axis: masked softmax and log-softmax, layer
//! normalisation, and the elementwise activations GELU (erf and tanh forms) and
//! SiLU, each with its backward maths.
//!
//! Layout: an input of shape `[.., C]` is read as `R` rows of `C` contiguous
//! values (`R` = product of the leading axes). The slice-level kernels take the
//! flat row-major data and `C`; the `Tensor`-level conveniences at the bottom of
//! this file wrap them for the common cases.
//!
//! Parallelism and determinism: when a call touches at least
//! [`PARALLEL_MIN_ELEMS`] values the rows are spread over the current rayon pool.
//! Every row is still computed by one thread with the same instructions in the
//! same order, so the bits never depend on the thread count. The only reduction
//! across rows (layer norm's `dgamma`/`dbeta`) sums fixed blocks of rows and then
//! adds the block sums in order, again independent of the thread count.
//!
//! Each kernel keeps a naive `f64` reference beside it; the tests check the fast
//! kernel against it and the backward maths against central finite differences
//! of the `f64` reference.

mod activation;
mod layer_norm;
mod softmax;
mod special;

pub use activation::{
    gelu_erf_backward_slice, gelu_erf_naive, gelu_erf_slice, gelu_erf_with_grad_slice,
    gelu_tanh_backward_slice, gelu_tanh_naive, gelu_tanh_slice, gelu_tanh_with_grad_slice,
    silu_backward_slice, silu_naive, silu_slice, silu_with_grad_slice,
};
pub use layer_norm::{
    layer_norm_backward, layer_norm_backward_rows, layer_norm_naive, layer_norm_rows,
    LayerNormGrads,
};
pub use softmax::{
    log_softmax_backward_rows, log_softmax_rows, softmax_backward_rows, softmax_naive, softmax_rows,
};
pub use special::{erf, erf_naive, exp};

use super::Tensor;
use rayon::prelude::*;

/// Below this many values a kernel runs on the calling thread: handing work to
/// rayon costs a few microseconds, more than a small row kernel takes.
pub const PARALLEL_MIN_ELEMS: usize = 1 << 15;

/// Rows handed to one rayon task: enough values per task to amortise the
/// hand-off, at least one row.
fn rows_per_task(c: usize) -> usize {
    (PARALLEL_MIN_ELEMS / 4 / c.max(1)).max(1)
}

/// Calls `f(r, out_row)` for every row `r` of `out` (rows of `c` values), in
/// parallel when `out` is large. Each row is written by exactly one call.
pub(crate) fn for_each_row(out: &mut [f32], c: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    if c == 0 {
        return;
    }
    if out.len() < PARALLEL_MIN_ELEMS {
        for (r, row) in out.chunks_mut(c).enumerate() {
            f(r, row);
        }
        return;
    }
    let per = rows_per_task(c);
    out.par_chunks_mut(per * c)
        .enumerate()
        .for_each(|(t, chunk)| {
            for (j, row) in chunk.chunks_mut(c).enumerate() {
                f(t * per + j, row);
            }
        });
}

/// Calls `f(offset, out_chunk)` over `out` in chunks, in parallel when large
/// (for elementwise maps, where every value is independent).
pub(crate) fn for_each_chunk(out: &mut [f32], f: impl Fn(usize, &mut [f32]) + Sync) {
    const CHUNK: usize = 1 << 13;
    if out.len() < PARALLEL_MIN_ELEMS {
        f(0, out);
        return;
    }
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(t, chunk)| f(t * CHUNK, chunk));
}

/// Sum of a slice with eight independent partial sums (so the compiler can keep
/// them in one SIMD register), combined in a fixed order.
#[inline]
pub(crate) fn sum_lanes(xs: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut chunks = xs.chunks_exact(8);
    for ch in &mut chunks {
        for l in 0..8 {
            acc[l] += ch[l];
        }
    }
    let mut tail = 0.0f32;
    for &x in chunks.remainder() {
        tail += x;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Dot product of two equal-length slices, same lane scheme as [`sum_lanes`].
#[inline]
pub(crate) fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0f32;
    for (&x, &y) in ca.remainder().iter().zip(cb.remainder()) {
        tail += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// The size of the last axis, panicking with the op's name for rank-0 input.
fn last_dim(x: &Tensor, op: &str) -> usize {
    assert!(
        x.rank() >= 1,
        "{op}: needs at least one axis, got shape {:?}",
        x.shape()
    );
    x.shape()[x.rank() - 1]
}

/// Checks that an additive mask broadcasts over `x` by repetition of its rows:
/// `mask`'s shape, leading 1s dropped, must be a trailing part of `x`'s shape
/// (e.g. `[Tq, Tk]` for scores `[B, heads, Tq, Tk]`).
fn check_mask(x: &Tensor, mask: &Tensor, op: &str) {
    let lead = mask.shape().iter().take_while(|&&d| d == 1).count();
    let core = &mask.shape()[lead..];
    let ok = mask.numel() > 0
        && x.shape().ends_with(core)
        && mask.shape().last() == x.shape().last()
        && x.numel().is_multiple_of(mask.numel());
    assert!(
        ok,
        "{op}: mask shape {:?} does not repeat over input shape {:?}",
        mask.shape(),
        x.shape()
    );
}

fn same_shape(a: &Tensor, b: &Tensor, op: &str) {
    assert_eq!(
        a.shape(),
        b.shape(),
        "{op}: shapes {:?} and {:?} differ",
        a.shape(),
        b.shape()
    );
}

/// Softmax over the last axis of `x` (`[.., C]`).
pub fn softmax(x: &Tensor) -> Tensor {
    let c = last_dim(x, "softmax");
    let mut out = Tensor::zeros(x.shape());
    softmax_rows(x.data(), None, out.data_mut(), c);
    out
}

/// Softmax over the last axis of `x + mask`; `mask` (additive, `-inf` or a large
/// negative number to hide a position) repeats over the leading axes of `x`.
/// A row whose entries are all `-inf` gives zeros.
pub fn softmax_masked(x: &Tensor, mask: &Tensor) -> Tensor {
    let c = last_dim(x, "softmax_masked");
    check_mask(x, mask, "softmax_masked");
    let mut out = Tensor::zeros(x.shape());
    softmax_rows(x.data(), Some(mask.data()), out.data_mut(), c);
    out
}

/// Gradient of softmax: given its output `y` and `dy`, returns `dx`.
pub fn softmax_backward(y: &Tensor, dy: &Tensor) -> Tensor {
    same_shape(y, dy, "softmax_backward");
    let c = last_dim(y, "softmax_backward");
    let mut dx = Tensor::zeros(y.shape());
    softmax_backward_rows(y.data(), dy.data(), dx.data_mut(), c);
    dx
}

/// Log-softmax over the last axis of `x` (`[.., C]`).
pub fn log_softmax(x: &Tensor) -> Tensor {
    let c = last_dim(x, "log_softmax");
    let mut out = Tensor::zeros(x.shape());
    log_softmax_rows(x.data(), None, out.data_mut(), c);
    out
}

/// Log-softmax of `x + mask` over the last axis (mask as in [`softmax_masked`]).
pub fn log_softmax_masked(x: &Tensor, mask: &Tensor) -> Tensor {
    let c = last_dim(x, "log_softmax_masked");
    check_mask(x, mask, "log_softmax_masked");
    let mut out = Tensor::zeros(x.shape());
    log_softmax_rows(x.data(), Some(mask.data()), out.data_mut(), c);
    out
}

/// Gradient of log-softmax: given its output `y` and `dy`, returns `dx`.
pub fn log_softmax_backward(y: &Tensor, dy: &Tensor) -> Tensor {
    same_shape(y, dy, "log_softmax_backward");
    let c = last_dim(y, "log_softmax_backward");
    let mut dx = Tensor::zeros(y.shape());
    log_softmax_backward_rows(y.data(), dy.data(), dx.data_mut(), c);
    dx
}

/// Layer normalisation over the last axis of `x` (`[.., C]`), with optional
/// per-channel scale `gamma` and shift `beta` (each `C` long).
pub fn layer_norm(x: &Tensor, gamma: Option<&[f32]>, beta: Option<&[f32]>, eps: f32) -> Tensor {
    layer_norm_with_stats(x, gamma, beta, eps).0
}

/// [`layer_norm`] that also returns the per-row mean and reciprocal standard
/// deviation (each `R` long) that the backward needs.
pub fn layer_norm_with_stats(
    x: &Tensor,
    gamma: Option<&[f32]>,
    beta: Option<&[f32]>,
    eps: f32,
) -> (Tensor, Vec<f32>, Vec<f32>) {
    let c = last_dim(x, "layer_norm");
    let rows = x.numel().checked_div(c).unwrap_or(0);
    let mut out = Tensor::zeros(x.shape());
    let mut mean = vec![0.0; rows];
    let mut rstd = vec![0.0; rows];
    layer_norm_rows(
        x.data(),
        gamma,
        beta,
        eps,
        out.data_mut(),
        &mut mean,
        &mut rstd,
        c,
    );
    (out, mean, rstd)
}

fn map_tensor(x: &Tensor, f: fn(&[f32], &mut [f32])) -> Tensor {
    let mut out = Tensor::zeros(x.shape());
    f(x.data(), out.data_mut());
    out
}

fn map_backward(x: &Tensor, dy: &Tensor, op: &str, f: fn(&[f32], &[f32], &mut [f32])) -> Tensor {
    same_shape(x, dy, op);
    let mut dx = Tensor::zeros(x.shape());
    f(x.data(), dy.data(), dx.data_mut());
    dx
}

/// GELU with the exact Gaussian CDF: `x · Φ(x) = x/2 · (1 + erf(x/√2))`.
pub fn gelu_erf(x: &Tensor) -> Tensor {
    map_tensor(x, gelu_erf_slice)
}

/// Gradient of [`gelu_erf`] at input `x`, times `dy`.
pub fn gelu_erf_backward(x: &Tensor, dy: &Tensor) -> Tensor {
    map_backward(x, dy, "gelu_erf_backward", gelu_erf_backward_slice)
}

/// GELU with the tanh approximation of Φ.
pub fn gelu_tanh(x: &Tensor) -> Tensor {
    map_tensor(x, gelu_tanh_slice)
}

/// Gradient of [`gelu_tanh`] at input `x`, times `dy`.
pub fn gelu_tanh_backward(x: &Tensor, dy: &Tensor) -> Tensor {
    map_backward(x, dy, "gelu_tanh_backward", gelu_tanh_backward_slice)
}

/// SiLU (swish): `x · σ(x)`.
pub fn silu(x: &Tensor) -> Tensor {
    map_tensor(x, silu_slice)
}

/// Gradient of [`silu`] at input `x`, times `dy`.
pub fn silu_backward(x: &Tensor, dy: &Tensor) -> Tensor {
    map_backward(x, dy, "silu_backward", silu_backward_slice)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_sums_match_plain_sums() {
        for n in [0, 1, 7, 8, 9, 33, 129] {
            let a = Tensor::randn(&[n], n as u64);
            let b = Tensor::randn(&[n], 100 + n as u64);
            let s: f64 = a.data().iter().map(|&x| x as f64).sum();
            let d: f64 = a
                .data()
                .iter()
                .zip(b.data())
                .map(|(&x, &y)| x as f64 * y as f64)
                .sum();
            assert!((sum_lanes(a.data()) as f64 - s).abs() < 1e-5, "n={n}");
            assert!(
                (dot_lanes(a.data(), b.data()) as f64 - d).abs() < 1e-5,
                "n={n}"
            );
        }
    }

    #[test]
    fn tensor_level_wrappers_keep_shapes_and_broadcast_masks() {
        let x = Tensor::randn(&[2, 3, 4, 5], 1);
        let mut m = vec![0.0f32; 20];
        m[3] = f32::NEG_INFINITY;
        let mask = Tensor::from_vec(m, &[1, 4, 5]);
        let y = softmax_masked(&x, &mask);
        assert_eq!(y.shape(), x.shape());
        // Row 0 of every [4, 5] block has position 3 hidden; row 1 has none hidden.
        for blk in 0..6 {
            assert_eq!(y.data()[blk * 20 + 3], 0.0);
            assert!(y.data()[blk * 20 + 5 + 3] > 0.0);
        }
        let ln = layer_norm(&x, None, None, 1e-5);
        let mean: f32 = ln.data()[..5].iter().sum::<f32>() / 5.0;
        assert!(mean.abs() < 1e-6);
        assert_eq!(gelu_erf(&x).shape(), x.shape());
    }

    #[test]
    #[should_panic(
        expected = "softmax_masked: mask shape [3, 5] does not repeat over input shape [2, 4, 5]"
    )]
    fn bad_mask_names_op_and_shapes() {
        let _ = softmax_masked(&Tensor::zeros(&[2, 4, 5]), &Tensor::zeros(&[3, 5]));
    }

    #[test]
    #[should_panic(expected = "gelu_erf_backward: shapes [2, 3] and [3, 2] differ")]
    fn backward_shape_mismatch_names_op_and_shapes() {
        let _ = gelu_erf_backward(&Tensor::zeros(&[2, 3]), &Tensor::zeros(&[3, 2]));
    }
}

/// Test helpers shared by the kernel files: central finite differences of an
/// `f64` reference.
#[cfg(test)]
pub(crate) mod check {
    /// Gradient of `L(x) = Σ dy · f(x)` by central differences in `f64`.
    pub fn finite_diff(x: &[f32], dy: &[f32], f: impl Fn(&[f64]) -> Vec<f64>) -> Vec<f64> {
        let h = 1e-5;
        let mut xs: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        let loss = |xs: &[f64]| -> f64 {
            f(xs)
                .iter()
                .zip(dy)
                .map(|(&y, &d)| if d == 0.0 { 0.0 } else { y * d as f64 })
                .sum()
        };
        (0..x.len())
            .map(|j| {
                let orig = xs[j];
                xs[j] = orig + h;
                let up = loss(&xs);
                xs[j] = orig - h;
                let down = loss(&xs);
                xs[j] = orig;
                (up - down) / (2.0 * h)
            })
            .collect()
    }

    /// Asserts `|got - want| <= atol + rtol·|want|` elementwise, naming `what`.
    pub fn assert_close(got: &[f32], want: &[f64], atol: f64, rtol: f64, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: lengths differ");
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            let ok = if w.is_infinite() {
                g as f64 == w
            } else {
                (g as f64 - w).abs() <= atol + rtol * w.abs()
            };
            assert!(ok, "{what}: element {i}: got {g}, want {w}");
        }
    }
}
