//! Tensor operations without gradients: broadcasting arithmetic, reductions,
//! shape moves and matrix products. The autograd ops call these for their
//! forward and backward passes.

use super::gemm::{gemm, gemm_batched, Transpose};
use super::{numel, strides, Tensor};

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
fn broadcast_strides(shape: &[usize], out: &[usize]) -> Vec<usize> {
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

/// Applies `f` elementwise over the broadcast of `a` and `b`.
pub fn zip_broadcast(a: &Tensor, b: &Tensor, op: &str, f: impl Fn(f32, f32) -> f32) -> Tensor {
    if a.shape() == b.shape() {
        let data = a
            .data()
            .iter()
            .zip(b.data())
            .map(|(&x, &y)| f(x, y))
            .collect();
        return Tensor::from_vec(data, a.shape());
    }
    let out = broadcast_shape(a.shape(), b.shape(), op);
    let n = numel(&out);
    // Fast path: b is a trailing block repeated over a (e.g. [B,T,C] + [C]).
    if out == a.shape() && b.numel() > 0 && a.shape().ends_with(b.shape()) {
        let bn = b.numel();
        let mut data = Vec::with_capacity(n);
        for chunk in a.data().chunks(bn) {
            data.extend(chunk.iter().zip(b.data()).map(|(&x, &y)| f(x, y)));
        }
        return Tensor::from_vec(data, &out);
    }
    let sa = broadcast_strides(a.shape(), &out);
    let sb = broadcast_strides(b.shape(), &out);
    let mut data = Vec::with_capacity(n);
    let mut idx = vec![0usize; out.len()];
    let (mut ia, mut ib) = (0usize, 0usize);
    for _ in 0..n {
        data.push(f(a.data()[ia], b.data()[ib]));
        // Odometer increment over the output index.
        for ax in (0..out.len()).rev() {
            idx[ax] += 1;
            ia += sa[ax];
            ib += sb[ax];
            if idx[ax] < out[ax] {
                break;
            }
            ia -= sa[ax] * out[ax];
            ib -= sb[ax] * out[ax];
            idx[ax] = 0;
        }
    }
    Tensor::from_vec(data, &out)
}

/// Sums `t` down to `shape`, undoing a broadcast (the backward of every
/// broadcasting binary op). `shape` must broadcast to `t`'s shape.
pub fn sum_to_shape(t: &Tensor, shape: &[usize]) -> Tensor {
    if t.shape() == shape {
        return t.clone();
    }
    let out = t.shape();
    assert_eq!(
        broadcast_shape(out, shape, "sum_to_shape"),
        out,
        "sum_to_shape: {shape:?} does not broadcast to {out:?}"
    );
    let mut acc = vec![0.0f32; numel(shape)];
    let s = broadcast_strides(shape, out);
    let mut idx = vec![0usize; out.len()];
    let mut j = 0usize;
    for &v in t.data() {
        acc[j] += v;
        for ax in (0..out.len()).rev() {
            idx[ax] += 1;
            j += s[ax];
            if idx[ax] < out[ax] {
                break;
            }
            j -= s[ax] * out[ax];
            idx[ax] = 0;
        }
    }
    Tensor::from_vec(acc, shape)
}

impl Tensor {
    /// Applies `f` to every element.
    pub fn map(&self, f: impl Fn(f32) -> f32) -> Tensor {
        Tensor::from_vec(self.data().iter().map(|&x| f(x)).collect(), self.shape())
    }

    /// `self + other`, broadcasting.
    pub fn add(&self, other: &Tensor) -> Tensor {
        zip_broadcast(self, other, "add", |x, y| x + y)
    }

    /// `self - other`, broadcasting.
    pub fn sub(&self, other: &Tensor) -> Tensor {
        zip_broadcast(self, other, "sub", |x, y| x - y)
    }

    /// `self * other`, broadcasting.
    pub fn mul(&self, other: &Tensor) -> Tensor {
        zip_broadcast(self, other, "mul", |x, y| x * y)
    }

    /// `self / other`, broadcasting.
    pub fn div(&self, other: &Tensor) -> Tensor {
        zip_broadcast(self, other, "div", |x, y| x / y)
    }

    /// `self * s`.
    pub fn scale(&self, s: f32) -> Tensor {
        self.map(|x| x * s)
    }

    /// In place `self += other` (same shape).
    pub fn add_assign(&mut self, other: &Tensor) {
        assert_eq!(
            self.shape(),
            other.shape(),
            "add_assign: shapes {:?} and {:?} differ",
            self.shape(),
            other.shape()
        );
        for (x, &y) in self.data_mut().iter_mut().zip(other.data()) {
            *x += y;
        }
    }

    /// Sum of all elements (accumulated in f64, so the order of a long sum
    /// barely matters).
    pub fn sum_all(&self) -> f32 {
        self.data().iter().map(|&x| x as f64).sum::<f64>() as f32
    }

    /// Mean of all elements.
    pub fn mean_all(&self) -> f32 {
        self.sum_all() / self.numel().max(1) as f32
    }

    /// Splits the shape around `axis` into (outer, len, inner) element counts.
    fn around(&self, axis: usize, op: &str) -> (usize, usize, usize) {
        assert!(
            axis < self.rank(),
            "{op}: axis {axis} out of range for shape {:?}",
            self.shape()
        );
        let outer = numel(&self.shape()[..axis]);
        let inner = numel(&self.shape()[axis + 1..]);
        (outer, self.shape()[axis], inner)
    }

    fn reduce_axis(
        &self,
        axis: usize,
        keepdim: bool,
        op: &str,
        init: f32,
        f: impl Fn(f32, f32) -> f32,
    ) -> Tensor {
        let (outer, len, inner) = self.around(axis, op);
        let mut out = vec![init; outer * inner];
        let d = self.data();
        for o in 0..outer {
            for l in 0..len {
                let row = &d[(o * len + l) * inner..(o * len + l + 1) * inner];
                let acc = &mut out[o * inner..(o + 1) * inner];
                for (a, &v) in acc.iter_mut().zip(row) {
                    *a = f(*a, v);
                }
            }
        }
        let mut shape = self.shape().to_vec();
        if keepdim {
            shape[axis] = 1;
        } else {
            shape.remove(axis);
        }
        Tensor::from_vec(out, &shape)
    }

    /// Sum along `axis`.
    pub fn sum_axis(&self, axis: usize, keepdim: bool) -> Tensor {
        self.reduce_axis(axis, keepdim, "sum_axis", 0.0, |a, v| a + v)
    }

    /// Mean along `axis`.
    pub fn mean_axis(&self, axis: usize, keepdim: bool) -> Tensor {
        let len = self.shape()[axis.min(self.rank().saturating_sub(1))].max(1) as f32;
        self.sum_axis(axis, keepdim).scale(1.0 / len)
    }

    /// Maximum along `axis`.
    pub fn max_axis(&self, axis: usize, keepdim: bool) -> Tensor {
        self.reduce_axis(axis, keepdim, "max_axis", f32::NEG_INFINITY, f32::max)
    }

    /// Reorders the axes: output axis `i` is input axis `perm[i]`.
    pub fn permute(&self, perm: &[usize]) -> Tensor {
        let r = self.rank();
        let mut seen = vec![false; r];
        assert!(
            perm.len() == r
                && perm
                    .iter()
                    .all(|&p| p < r && !std::mem::replace(&mut seen[p], true)),
            "permute: {perm:?} is not a permutation of the axes of {:?}",
            self.shape()
        );
        let out_shape: Vec<usize> = perm.iter().map(|&p| self.shape()[p]).collect();
        let in_strides = strides(self.shape());
        let s: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
        let n = self.numel();
        let mut data = Vec::with_capacity(n);
        let mut idx = vec![0usize; r];
        let mut src = 0usize;
        for _ in 0..n {
            data.push(self.data()[src]);
            for ax in (0..r).rev() {
                idx[ax] += 1;
                src += s[ax];
                if idx[ax] < out_shape[ax] {
                    break;
                }
                src -= s[ax] * out_shape[ax];
                idx[ax] = 0;
            }
        }
        Tensor::from_vec(data, &out_shape)
    }

    /// Swaps axes `a` and `b`.
    pub fn transpose(&self, a: usize, b: usize) -> Tensor {
        let mut perm: Vec<usize> = (0..self.rank()).collect();
        perm.swap(a, b);
        self.permute(&perm)
    }

    /// Elements `start..start+len` along `axis`.
    pub fn narrow(&self, axis: usize, start: usize, len: usize) -> Tensor {
        let (outer, dim, inner) = self.around(axis, "narrow");
        assert!(
            start + len <= dim,
            "narrow: range {start}..{} out of bounds for axis {axis} of {:?}",
            start + len,
            self.shape()
        );
        let mut data = Vec::with_capacity(outer * len * inner);
        for o in 0..outer {
            let base = (o * dim + start) * inner;
            data.extend_from_slice(&self.data()[base..base + len * inner]);
        }
        let mut shape = self.shape().to_vec();
        shape[axis] = len;
        Tensor::from_vec(data, &shape)
    }

    /// Joins tensors along `axis`; all other axes must agree.
    pub fn concat(parts: &[&Tensor], axis: usize) -> Tensor {
        assert!(!parts.is_empty(), "concat: no tensors");
        let first = parts[0].shape();
        for p in parts {
            let ok = p.rank() == first.len()
                && (0..first.len()).all(|i| i == axis || p.shape()[i] == first[i]);
            assert!(
                ok,
                "concat: shapes {first:?} and {:?} differ off axis {axis}",
                p.shape()
            );
        }
        let (outer, _, inner) = parts[0].around(axis, "concat");
        let total: usize = parts.iter().map(|p| p.shape()[axis]).sum();
        let mut data = Vec::with_capacity(outer * total * inner);
        for o in 0..outer {
            for p in parts {
                let len = p.shape()[axis] * inner;
                data.extend_from_slice(&p.data()[o * len..(o + 1) * len]);
            }
        }
        let mut shape = first.to_vec();
        shape[axis] = total;
        Tensor::from_vec(data, &shape)
    }

    /// Picks entries `idx` along `axis` (an embedding lookup when `axis == 0`).
    pub fn index_select(&self, axis: usize, idx: &[usize]) -> Tensor {
        let (outer, dim, inner) = self.around(axis, "index_select");
        let mut data = Vec::with_capacity(outer * idx.len() * inner);
        for o in 0..outer {
            for &i in idx {
                assert!(
                    i < dim,
                    "index_select: index {i} out of range for axis {axis} of {:?}",
                    self.shape()
                );
                let base = (o * dim + i) * inner;
                data.extend_from_slice(&self.data()[base..base + inner]);
            }
        }
        let mut shape = self.shape().to_vec();
        shape[axis] = idx.len();
        Tensor::from_vec(data, &shape)
    }

    /// Matrix product over the last two axes, with either operand transposed.
    ///
    /// `self` is `[.., M, K]` (`[.., K, M]` when `ta == T`); `other` is
    /// `[.., K, N]` (`[.., N, K]` when `tb == T`), or rank 2 and shared by every
    /// batch entry (a Linear layer's weight). Leading axes must match exactly.
    pub fn matmul_t(&self, other: &Tensor, ta: Transpose, tb: Transpose) -> Tensor {
        assert!(
            self.rank() >= 2 && other.rank() >= 2,
            "matmul: operands {:?} and {:?} need two axes",
            self.shape(),
            other.shape()
        );
        let ra = self.rank();
        let rb = other.rank();
        let (m, ka) = match ta {
            Transpose::N => (self.shape()[ra - 2], self.shape()[ra - 1]),
            Transpose::T => (self.shape()[ra - 1], self.shape()[ra - 2]),
        };
        let (kb, n) = match tb {
            Transpose::N => (other.shape()[rb - 2], other.shape()[rb - 1]),
            Transpose::T => (other.shape()[rb - 1], other.shape()[rb - 2]),
        };
        let batch_a = &self.shape()[..ra - 2];
        let batch_b = &other.shape()[..rb - 2];
        assert!(
            ka == kb && (rb == 2 || batch_a == batch_b),
            "matmul ({ta:?}{tb:?}): shapes {:?} and {:?} do not multiply",
            self.shape(),
            other.shape()
        );
        let k = ka;
        let batch = numel(batch_a);
        let mut out_shape = batch_a.to_vec();
        out_shape.extend([m, n]);
        let mut c = vec![0.0f32; batch * m * n];
        if rb == 2 && ta == Transpose::N {
            // A shared right operand: fold the batch into M for one big GEMM.
            gemm(
                batch * m,
                k,
                n,
                self.data(),
                ta,
                other.data(),
                tb,
                &mut c,
                false,
            );
        } else {
            // One product per batch entry; small entries are spread over the pool.
            let b_step = if rb == 2 { 0 } else { k * n };
            gemm_batched(
                batch,
                m,
                k,
                n,
                self.data(),
                m * k,
                ta,
                other.data(),
                b_step,
                tb,
                &mut c,
                false,
            );
        }
        Tensor::from_vec(c, &out_shape)
    }

    /// `self · other` with neither operand transposed.
    pub fn matmul(&self, other: &Tensor) -> Tensor {
        self.matmul_t(other, Transpose::N, Transpose::N)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcast_add_matches_explicit_loops() {
        let a = Tensor::randn(&[2, 3, 4], 1);
        let b = Tensor::randn(&[2, 1, 4], 2);
        let c = a.add(&b);
        for i in 0..2 {
            for j in 0..3 {
                for k in 0..4 {
                    let want = a.data()[i * 12 + j * 4 + k] + b.data()[i * 4 + k];
                    assert_eq!(c.data()[i * 12 + j * 4 + k], want);
                }
            }
        }
        let row = Tensor::randn(&[4], 3);
        let d = a.mul(&row);
        assert_eq!(d.data()[5], a.data()[5] * row.data()[1]);
        assert_eq!(sum_to_shape(&c, &[2, 1, 4]).shape(), &[2, 1, 4]);
        let s = sum_to_shape(&Tensor::ones(&[2, 3, 4]), &[3, 1]);
        assert_eq!(s.data(), &[8.0, 8.0, 8.0]);
    }

    #[test]
    #[should_panic(expected = "add: shapes [2, 3] and [4] do not broadcast")]
    fn broadcast_mismatch_names_op_and_shapes() {
        let _ = Tensor::zeros(&[2, 3]).add(&Tensor::zeros(&[4]));
    }

    #[test]
    fn shape_moves_round_trip() {
        let a = Tensor::randn(&[2, 3, 5], 4);
        assert_eq!(a.permute(&[2, 0, 1]).permute(&[1, 2, 0]), a);
        let parts = [a.narrow(1, 0, 1), a.narrow(1, 1, 2)];
        assert_eq!(Tensor::concat(&[&parts[0], &parts[1]], 1), a);
        let sel = a.index_select(1, &[2, 0]);
        assert_eq!(sel.narrow(1, 1, 1), a.narrow(1, 0, 1));
        assert_eq!(a.sum_axis(1, false).shape(), &[2, 5]);
        assert_eq!(a.max_axis(2, true).shape(), &[2, 3, 1]);
    }

    #[test]
    fn batched_matmul_with_transposes() {
        let a = Tensor::randn(&[3, 4, 5], 5);
        let b = Tensor::randn(&[3, 5, 6], 6);
        let c = a.matmul(&b);
        let c2 = a
            .transpose(1, 2)
            .matmul_t(&b.transpose(1, 2), Transpose::T, Transpose::T);
        for (x, y) in c.data().iter().zip(c2.data()) {
            assert!((x - y).abs() < 1e-5);
        }
        let w = Tensor::randn(&[6, 5], 7);
        let lin = a.matmul_t(&w, Transpose::N, Transpose::T);
        assert_eq!(lin.shape(), &[3, 4, 6]);
    }
}
