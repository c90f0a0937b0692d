//! Differentiable operations on [`Var`](super::Var), one file per family.
//!
//! Each op computes its value with the plain tensor code (no gradients), then, only when
//! [`needs_grad`](super::needs_grad) holds, saves what its backward needs (shared `Arc`
//! handles to input or output values, never copies) and records a node. Backward closures
//! take the output gradient by value, so most of them update it in place and hand it on.

pub mod activation;
pub mod attention;
pub mod dropout;
pub mod elementwise;
pub mod layernorm;
pub mod loss;
pub mod matmul;
pub mod reduce;
pub mod shape;
pub mod softmax;

use crate::tensor::ops::{broadcast_shape, sum_to_shape};
use crate::tensor::Tensor;

/// Sums a gradient of a broadcast result back to the `shape` of the operand it came from.
/// Moves `g` when nothing was broadcast; sums contiguous repeats directly when `shape`
/// (without leading ones) is a trailing block of `g`'s shape (a bias `[C]` under
/// `[B, T, C]`), and falls back to the general odometer otherwise.
pub(crate) fn reduce_to(g: Tensor, shape: &[usize]) -> Tensor {
    if g.shape() == shape {
        return g;
    }
    let core: &[usize] = {
        let lead = shape.iter().take_while(|&&d| d == 1).count();
        &shape[lead..]
    };
    if g.shape().ends_with(core) {
        let n = crate::tensor::numel(core);
        let mut acc = vec![0.0f32; n];
        if n > 0 {
            for chunk in g.data().chunks(n) {
                for (a, &v) in acc.iter_mut().zip(chunk) {
                    *a += v;
                }
            }
        }
        return Tensor::from_vec(acc, shape);
    }
    sum_to_shape(&g, shape)
}

/// In place `g[i] = f(g[i], other[i])` where `other` broadcasts to `g`'s shape; allocates
/// only for broadcasts that are not a repeated trailing block.
pub(crate) fn zip_into(
    g: &mut Tensor,
    other: &Tensor,
    op: &str,
    f: impl Fn(f32, f32) -> f32 + Sync,
) {
    if other.shape() == g.shape() {
        let od = other.data();
        par_chunks(g.data_mut(), |off, c| zip_repeating(c, off, od, &f));
        return;
    }
    let out = broadcast_shape(g.shape(), other.shape(), op);
    assert_eq!(
        out,
        g.shape(),
        "{op}: {:?} does not broadcast to {:?}",
        other.shape(),
        g.shape()
    );
    let n = other.numel();
    if n > 0 && g.shape().ends_with(other.shape()) {
        let od = other.data();
        par_chunks(g.data_mut(), |off, c| zip_repeating(c, off, od, &f));
        return;
    }
    let r = crate::tensor::ops::zip_broadcast(g, other, op, f);
    *g = r;
}

/// Below this many values an elementwise pass stays on the calling thread.
const PAR_MIN: usize = 1 << 15;
/// Values per rayon task in an elementwise pass.
const PAR_CHUNK: usize = 1 << 13;

/// Calls `f(offset, chunk)` over `out` in fixed chunks, spread over the rayon pool when
/// `out` is large. Each value is written by one call and depends only on its position, so
/// the result does not depend on the thread count.
pub(crate) fn par_chunks(out: &mut [f32], f: impl Fn(usize, &mut [f32]) + Sync) {
    use rayon::prelude::*;
    if out.len() < PAR_MIN {
        f(0, out);
    } else {
        out.par_chunks_mut(PAR_CHUNK)
            .enumerate()
            .for_each(|(i, c)| f(i * PAR_CHUNK, c));
    }
}

/// `f(a, b)` elementwise: same shapes or `b` a repeated trailing block of `a` run in
/// parallel; other broadcasts go through [`crate::tensor::ops::zip_broadcast`].
pub(crate) fn par_zip(
    a: &Tensor,
    b: &Tensor,
    op: &str,
    f: impl Fn(f32, f32) -> f32 + Sync,
) -> Tensor {
    let n = b.numel();
    let fast = a.shape() == b.shape()
        || (n > 0
            && a.shape().ends_with(b.shape())
            && broadcast_shape(a.shape(), b.shape(), op) == a.shape());
    if !fast {
        return crate::tensor::ops::zip_broadcast(a, b, op, f);
    }
    let mut out = a.clone();
    let bd = b.data();
    par_chunks(out.data_mut(), |off, c| zip_repeating(c, off, bd, &f));
    out
}

/// `x[i] = f(x[i], b[(off + i) mod len(b)])`, walking `x` in runs that line up with `b`
/// so that each run is a plain zip the compiler can vectorise.
pub(crate) fn zip_repeating(x: &mut [f32], off: usize, b: &[f32], f: &impl Fn(f32, f32) -> f32) {
    let n = b.len();
    let mut j = off % n;
    let mut pos = 0;
    while pos < x.len() {
        let run = (n - j).min(x.len() - pos);
        for (v, &w) in x[pos..pos + run].iter_mut().zip(&b[j..j + run]) {
            *v = f(*v, w);
        }
        pos += run;
        j = 0;
    }
}
