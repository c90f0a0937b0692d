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
pub(crate) fn zip_into(g: &mut Tensor, other: &Tensor, op: &str, f: impl Fn(f32, f32) -> f32) {
    if other.shape() == g.shape() {
        for (x, &y) in g.data_mut().iter_mut().zip(other.data()) {
            *x = f(*x, y);
        }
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
        for chunk in g.data_mut().chunks_mut(n) {
            for (x, &y) in chunk.iter_mut().zip(other.data()) {
                *x = f(*x, y);
            }
        }
        return;
    }
    let r = crate::tensor::ops::zip_broadcast(g, other, op, f);
    *g = r;
}
