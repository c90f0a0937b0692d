//! NumPy-style broadcasting for elementwise binary ops, and its adjoint
//! (summing a broadcast gradient back to the operand's shape).
//!
//! Shapes are aligned at their trailing axes and a size-1 axis stretches, so
//! `[B, T, C] + [C]` and `[B, T, C] * [B, 1, C]` both work. To stay fast in
//! training loops, neither op walks an index odometer per element. First the
//! broadcast is *collapsed*: size-1 output axes are dropped and neighbouring
//! axes merge wherever every operand continues contiguously across them (or
//! is stretched across both). `[B, T, C] + [C]` collapses to `[B·T, C]` with
//! the `[C]` operand repeated per row; `[B, T, C] * [B, 1, C]` stays
//! `[B, T, C]`. The innermost collapsed axis then runs as one tight loop over
//! slices (each operand either contiguous or a single repeated value), which
//! the compiler vectorises, and only the few outer axes are counted.
//! [`zip_broadcast_naive`] is the per-element reference the tests check against.

use super::{numel, strides, Tensor};
use rayon::prelude::*;

/// Below this many output values an elementwise op stays on the calling thread.
const PARALLEL_MIN: usize = 1 << 16;

/// The NumPy broadcast of two shapes (trailing axes aligned; size-1 axes stretch).
/// Panics with `op` and both shapes when they are incompatible.
pub fn broadcast_shape(a: &[usize], b: &[usize], op: &str) -> Vec<usize> {
    let r = a.len().max(b.len());
    let mut out = vec![0; r];
    for i in 0..r {
        let da = if i + a.len() >= r {
            a[i + a.len() - r]
        } else {
            1
        };
        let db = if i + b.len() >= r {
            b[i + b.len() - r]
        } else {
            1
        };
        out[i] = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            panic!("{op}: shapes {a:?} and {b:?} do not broadcast");
        };
    }
    out
}

/// Strides of `shape` read as if broadcast to `out` (0 on stretched axes).
pub(crate) fn broadcast_strides(shape: &[usize], out: &[usize]) -> Vec<usize> {
    let s = strides(shape);
    let off = out.len() - shape.len();
    (0..out.len())
        .map(|i| {
            if i < off || shape[i - off] == 1 {
                0
            } else {
                s[i - off]
            }
        })
        .collect()
}

/// A broadcast collapsed to as few axes as possible: `dims` of the output and,
/// per operand, the stride along each of them.
#[derive(Debug, PartialEq)]
pub(crate) struct Collapsed {
    pub dims: Vec<usize>,
    pub strides: Vec<Vec<usize>>,
}

/// Collapses the broadcast of operands with `strides` (each already broadcast
/// to `out`) as the module doc describes. Always returns at least one axis.
pub(crate) fn collapse(out: &[usize], operand_strides: &[Vec<usize>]) -> Collapsed {
    let mut dims: Vec<usize> = Vec::new();
    let mut st: Vec<Vec<usize>> = vec![Vec::new(); operand_strides.len()];
    for ax in 0..out.len() {
        if out[ax] == 1 {
            continue;
        }
        let mergeable = !dims.is_empty()
            && operand_strides.iter().zip(&st).all(|(s, acc)| {
                // The previous merged axis continues into this one.
                *acc.last().unwrap_or(&0) == s[ax] * out[ax]
            });
        if mergeable {
            let last = dims.len() - 1;
            dims[last] *= out[ax];
            for (s, acc) in operand_strides.iter().zip(st.iter_mut()) {
                acc[last] = s[ax];
            }
        } else {
            dims.push(out[ax]);
            for (s, acc) in operand_strides.iter().zip(st.iter_mut()) {
                acc.push(s[ax]);
            }
        }
    }
    if dims.is_empty() {
        dims.push(1);
        for acc in st.iter_mut() {
            acc.push(0);
        }
    }
    Collapsed { dims, strides: st }
}

/// Offsets of row `row` (an index over all collapsed axes but the last) in
/// each of two operands.
#[inline]
fn row_offsets(c: &Collapsed, mut row: usize) -> (usize, usize) {
    let (mut oa, mut ob) = (0, 0);
    for ax in (0..c.dims.len() - 1).rev() {
        let i = row % c.dims[ax];
        row /= c.dims[ax];
        oa += i * c.strides[0][ax];
        ob += i * c.strides[1][ax];
    }
    (oa, ob)
}

/// One output row: the innermost collapsed axis, each operand contiguous
/// (stride 1) or a repeated value (stride 0).
#[inline(always)]
fn zip_row<F: Fn(f32, f32) -> f32>(
    out: &mut [f32],
    a: &[f32],
    sa: usize,
    b: &[f32],
    sb: usize,
    f: &F,
) {
    let n = out.len();
    match (sa, sb) {
        (1, 1) => {
            for ((o, &x), &y) in out.iter_mut().zip(&a[..n]).zip(&b[..n]) {
                *o = f(x, y);
            }
        }
        (1, 0) => {
            let y = b[0];
            for (o, &x) in out.iter_mut().zip(&a[..n]) {
                *o = f(x, y);
            }
        }
        (0, 1) => {
            let x = a[0];
            for (o, &y) in out.iter_mut().zip(&b[..n]) {
                *o = f(x, y);
            }
        }
        _ => {
            for (j, o) in out.iter_mut().enumerate() {
                *o = f(a[j * sa], b[j * sb]);
            }
        }
    }
}

/// The output shape and collapsed broadcast of a binary op on `a` and `b`.
fn plan(a: &Tensor, b: &Tensor, op: &str) -> (Vec<usize>, Collapsed) {
    let out_shape = if a.shape() == b.shape() {
        a.shape().to_vec()
    } else {
        broadcast_shape(a.shape(), b.shape(), op)
    };
    let c = collapse(
        &out_shape,
        &[
            broadcast_strides(a.shape(), &out_shape),
            broadcast_strides(b.shape(), &out_shape),
        ],
    );
    (out_shape, c)
}

/// Fills `chunk` (whole rows of the innermost collapsed axis, the first being
/// row `first_row`) with `f(a, b)`.
fn zip_rows<F: Fn(f32, f32) -> f32>(
    c: &Collapsed,
    a: &[f32],
    b: &[f32],
    first_row: usize,
    chunk: &mut [f32],
    f: &F,
) {
    let inner = *c.dims.last().unwrap_or(&1);
    let (sa, sb) = (
        *c.strides[0].last().unwrap_or(&0),
        *c.strides[1].last().unwrap_or(&0),
    );
    for (r, o) in chunk.chunks_mut(inner).enumerate() {
        let (oa, ob) = row_offsets(c, first_row + r);
        zip_row(o, &a[oa..], sa, &b[ob..], sb, f);
    }
}

/// Applies `f` elementwise over the broadcast of `a` and `b` on the calling
/// thread; `op` names the operation in the panic for incompatible shapes.
pub fn zip_broadcast<F>(a: &Tensor, b: &Tensor, op: &str, f: F) -> Tensor
where
    F: Fn(f32, f32) -> f32,
{
    let (shape, c) = plan(a, b, op);
    let mut out = vec![0.0f32; numel(&shape)];
    if !out.is_empty() {
        zip_rows(&c, a.data(), b.data(), 0, &mut out, &f);
    }
    Tensor::from_vec(out, &shape)
}

/// [`zip_broadcast`] spread over the rayon pool when the output is large
/// (every value is independent, so the bits do not depend on the thread count).
pub fn zip_broadcast_par<F>(a: &Tensor, b: &Tensor, op: &str, f: F) -> Tensor
where
    F: Fn(f32, f32) -> f32 + Sync,
{
    let (shape, c) = plan(a, b, op);
    let n = numel(&shape);
    if n < PARALLEL_MIN {
        return zip_broadcast(a, b, op, f);
    }
    let mut out = vec![0.0f32; n];
    let inner = *c.dims.last().unwrap_or(&1);
    let rows_per = (PARALLEL_MIN / 4 / inner).max(1);
    out.par_chunks_mut(rows_per * inner)
        .enumerate()
        .for_each(|(t, chunk)| zip_rows(&c, a.data(), b.data(), t * rows_per, chunk, &f));
    Tensor::from_vec(out, &shape)
}

/// Reference: [`zip_broadcast`] by an index odometer, one element at a time.
pub fn zip_broadcast_naive(a: &Tensor, b: &Tensor, f: impl Fn(f32, f32) -> f32) -> Tensor {
    let out = broadcast_shape(a.shape(), b.shape(), "zip_broadcast_naive");
    let (sa, sb) = (
        broadcast_strides(a.shape(), &out),
        broadcast_strides(b.shape(), &out),
    );
    let data = (0..numel(&out))
        .map(|flat| {
            let (mut rem, mut ia, mut ib) = (flat, 0, 0);
            for ax in (0..out.len()).rev() {
                let i = rem % out[ax];
                rem /= out[ax];
                ia += i * sa[ax];
                ib += i * sb[ax];
            }
            f(a.data()[ia], b.data()[ib])
        })
        .collect();
    Tensor::from_vec(data, &out)
}

/// Sums `t` down to `shape`, undoing a broadcast (the backward of every
/// broadcasting binary op). `shape` must broadcast to `t`'s shape; leading
/// axes `t` has beyond `shape` are summed away. Sums run in a fixed order, so
/// the bits do not depend on the thread count.
pub fn sum_to_shape(t: &Tensor, shape: &[usize]) -> Tensor {
    if t.shape() == shape {
        return t.clone();
    }
    let out = t.shape();
    let ok = shape.len() <= out.len()
        && shape
            .iter()
            .zip(&out[out.len() - shape.len()..])
            .all(|(&s, &o)| s == o || s == 1);
    assert!(ok, "sum_to_shape: {shape:?} does not broadcast to {out:?}");
    let mut acc = vec![0.0f32; numel(shape)];
    if t.numel() == 0 {
        return Tensor::from_vec(acc, shape);
    }
    // Operand 0 is the (stretched) target, operand 1 the contiguous input.
    let c = collapse(out, &[broadcast_strides(shape, out), strides(out)]);
    let inner = *c.dims.last().unwrap_or(&1);
    let s_inner = *c.strides[0].last().unwrap_or(&0);
    for (r, row) in t.data().chunks(inner).enumerate() {
        let (oa, _) = row_offsets(&c, r);
        if s_inner == 0 {
            // The whole row folds into one target value.
            acc[oa] += super::kernels::sum_lanes(row);
        } else {
            for (dst, &v) in acc[oa..oa + inner].iter_mut().zip(row) {
                *dst += v;
            }
        }
    }
    Tensor::from_vec(acc, shape)
}

/// Reference: [`sum_to_shape`] one element at a time, accumulated in `f64`.
pub fn sum_to_shape_naive(t: &Tensor, shape: &[usize]) -> Tensor {
    let out = t.shape();
    let s = broadcast_strides(shape, out);
    let mut acc = vec![0.0f64; numel(shape)];
    for (flat, &v) in t.data().iter().enumerate() {
        let (mut rem, mut j) = (flat, 0);
        for ax in (0..out.len()).rev() {
            j += (rem % out[ax]) * s[ax];
            rem /= out[ax];
        }
        acc[j] += v as f64;
    }
    Tensor::from_vec(acc.into_iter().map(|v| v as f32).collect(), shape)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn collapse_merges_what_it_can() {
        let out = [4, 5, 6];
        let c = collapse(&out, &[strides(&out), broadcast_strides(&[6], &out)]);
        assert_eq!(c.dims, vec![20, 6]);
        assert_eq!(c.strides, vec![vec![6, 1], vec![0, 1]]);
        let c = collapse(&out, &[strides(&out), broadcast_strides(&[4, 1, 6], &out)]);
        assert_eq!(c.dims, vec![4, 5, 6]);
        let c = collapse(&out, &[strides(&out), strides(&out)]);
        assert_eq!(c.dims, vec![120]);
        let c = collapse(&out, &[strides(&out), broadcast_strides(&[4, 5, 1], &out)]);
        assert_eq!(
            (c.dims, c.strides),
            (vec![20, 6], vec![vec![6, 1], vec![1, 0]])
        );
    }
}
