//! Tensor operations without gradients: broadcasting arithmetic, reductions,
//! shape moves and matrix products. The autograd ops call these for their
//! forward and backward passes.

pub use super::broadcast::{broadcast_shape, sum_to_shape, zip_broadcast, zip_broadcast_par};
use super::gemm::{gemm, gemm_batched, Transpose};
use super::{numel, Tensor};

impl Tensor {
    /// Applies `f` to every element.
    pub fn map(&self, f: impl Fn(f32) -> f32) -> Tensor {
        Tensor::from_vec(self.data().iter().map(|&x| f(x)).collect(), self.shape())
    }

    /// `self + other`, broadcasting.
    pub fn add(&self, other: &Tensor) -> Tensor {
        zip_broadcast_par(self, other, "add", |x, y| x + y)
    }

    /// `self - other`, broadcasting.
    pub fn sub(&self, other: &Tensor) -> Tensor {
        zip_broadcast_par(self, other, "sub", |x, y| x - y)
    }

    /// `self * other`, broadcasting.
    pub fn mul(&self, other: &Tensor) -> Tensor {
        zip_broadcast_par(self, other, "mul", |x, y| x * y)
    }

    /// `self / other`, broadcasting.
    pub fn div(&self, other: &Tensor) -> Tensor {
        zip_broadcast_par(self, other, "div", |x, y| x / y)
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
    pub(crate) fn around(&self, axis: usize, op: &str) -> (usize, usize, usize) {
        assert!(
            axis < self.rank(),
            "{op}: axis {axis} out of range for shape {:?}",
            self.shape()
        );
        let outer = numel(&self.shape()[..axis]);
        let inner = numel(&self.shape()[axis + 1..]);
        (outer, self.shape()[axis], inner)
    }

    /// Reduces along `axis` with `f` from `init`. Layout `[outer, len, inner]`
    /// around the axis: when `inner == 1` (the last axis) each output is one
    /// contiguous row folded by `row` (spread over the pool when large, one
    /// row per thread, so the bits do not depend on the thread count);
    /// otherwise whole `inner`-long rows are combined in order.
    fn reduce_axis(
        &self,
        axis: usize,
        keepdim: bool,
        op: &str,
        init: f32,
        f: impl Fn(f32, f32) -> f32,
        row: impl Fn(&[f32]) -> f32 + Sync,
    ) -> Tensor {
        let (outer, len, inner) = self.around(axis, op);
        let mut out = vec![init; outer * inner];
        let d = self.data();
        if inner == 1 && len > 0 {
            if d.len() >= 1 << 16 {
                use rayon::prelude::*;
                out.par_iter_mut()
                    .enumerate()
                    .with_min_len(((1 << 14) / len).max(1))
                    .for_each(|(o, v)| *v = row(&d[o * len..(o + 1) * len]));
            } else {
                for (o, v) in out.iter_mut().enumerate() {
                    *v = row(&d[o * len..(o + 1) * len]);
                }
            }
        } else {
            for o in 0..outer {
                for l in 0..len {
                    let src = &d[(o * len + l) * inner..(o * len + l + 1) * inner];
                    let acc = &mut out[o * inner..(o + 1) * inner];
                    for (a, &v) in acc.iter_mut().zip(src) {
                        *a = f(*a, v);
                    }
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
        self.reduce_axis(
            axis,
            keepdim,
            "sum_axis",
            0.0,
            |a, v| a + v,
            super::kernels::sum_lanes,
        )
    }

    /// Mean along `axis`.
    pub fn mean_axis(&self, axis: usize, keepdim: bool) -> Tensor {
        let (_, len, _) = self.around(axis, "mean_axis");
        self.sum_axis(axis, keepdim).scale(1.0 / len.max(1) as f32)
    }

    /// Maximum along `axis`.
    pub fn max_axis(&self, axis: usize, keepdim: bool) -> Tensor {
        self.reduce_axis(
            axis,
            keepdim,
            "max_axis",
            f32::NEG_INFINITY,
            f32::max,
            |r| r.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        )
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
