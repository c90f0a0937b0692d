//! Shape moves that copy data: permute/transpose, narrow, concat and stack,
//! index_select and gather, and their adjoints (`index_add`, `scatter_add`)
//! for the autograd backward passes. Every result is a fresh contiguous tensor.

use super::broadcast::collapse;
use super::{numel, strides, Tensor};

impl Tensor {
    /// Reorders the axes: output axis `i` is input axis `perm[i]`.
    ///
    /// Axes that stay neighbours in the same order are merged first, so the
    /// copy runs row by row: a slice copy when the last axis stays last (the
    /// usual `[B, T, heads, dh] -> [B, heads, T, dh]`), a strided gather otherwise.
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
        let mut data = vec![0.0f32; self.numel()];
        if data.is_empty() {
            return Tensor::from_vec(data, &out_shape);
        }
        let c = collapse(&out_shape, &[s]);
        let inner = *c.dims.last().unwrap_or(&1);
        let s_inner = *c.strides[0].last().unwrap_or(&0);
        let src = self.data();
        for (row, out) in data.chunks_mut(inner).enumerate() {
            let (mut rem, mut off) = (row, 0);
            for ax in (0..c.dims.len() - 1).rev() {
                off += (rem % c.dims[ax]) * c.strides[0][ax];
                rem /= c.dims[ax];
            }
            if s_inner == 1 {
                out.copy_from_slice(&src[off..off + inner]);
            } else {
                for (j, o) in out.iter_mut().enumerate() {
                    *o = src[off + j * s_inner];
                }
            }
        }
        Tensor::from_vec(data, &out_shape)
    }

    /// Reference: [`Tensor::permute`] one element at a time.
    pub fn permute_naive(&self, perm: &[usize]) -> Tensor {
        let out_shape: Vec<usize> = perm.iter().map(|&p| self.shape()[p]).collect();
        let in_strides = strides(self.shape());
        let data = (0..self.numel())
            .map(|flat| {
                let (mut rem, mut src) = (flat, 0);
                for ax in (0..out_shape.len()).rev() {
                    src += (rem % out_shape[ax]) * in_strides[perm[ax]];
                    rem /= out_shape[ax];
                }
                self.data()[src]
            })
            .collect();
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

    /// Picks along `axis` by a full index tensor (PyTorch's `gather`): `idx`
    /// has shape `idx_shape`, equal to `self`'s shape except along `axis`, and
    /// `out[.., j, ..] = self[.., idx[.., j, ..], ..]`. Cross-entropy uses it to
    /// read the target logit of every row (`idx_shape = [.., 1]`).
    pub fn gather(&self, axis: usize, idx: &[usize], idx_shape: &[usize]) -> Tensor {
        let (outer, dim, inner) = self.around(axis, "gather");
        let ok = idx_shape.len() == self.rank()
            && (0..self.rank()).all(|i| i == axis || idx_shape[i] == self.shape()[i])
            && idx.len() == numel(idx_shape);
        assert!(
            ok,
            "gather: index shape {idx_shape:?} ({} indices) does not fit {:?} along axis {axis}",
            idx.len(),
            self.shape()
        );
        let len = idx_shape[axis];
        let mut data = Vec::with_capacity(idx.len());
        for o in 0..outer {
            for j in 0..len {
                for i in 0..inner {
                    let k = idx[(o * len + j) * inner + i];
                    assert!(
                        k < dim,
                        "gather: index {k} out of range for axis {axis} of {:?}",
                        self.shape()
                    );
                    data.push(self.data()[(o * dim + k) * inner + i]);
                }
            }
        }
        Tensor::from_vec(data, idx_shape)
    }

    /// The adjoint of [`Tensor::gather`]: a tensor of `shape` with `src`'s
    /// values added at the places `gather` would have read them from (repeated
    /// indices add up). `src` has the index's shape.
    pub fn scatter_add(shape: &[usize], axis: usize, idx: &[usize], src: &Tensor) -> Tensor {
        let mut out = Tensor::zeros(shape);
        let (outer, dim, inner) = out.around(axis, "scatter_add");
        let ok = src.rank() == shape.len()
            && (0..shape.len()).all(|i| i == axis || src.shape()[i] == shape[i])
            && idx.len() == src.numel();
        assert!(
            ok,
            "scatter_add: source {:?} ({} indices) does not fit {shape:?} along axis {axis}",
            src.shape(),
            idx.len()
        );
        let len = src.shape()[axis];
        let d = out.data_mut();
        for o in 0..outer {
            for j in 0..len {
                for i in 0..inner {
                    let at = (o * len + j) * inner + i;
                    let k = idx[at];
                    assert!(
                        k < dim,
                        "scatter_add: index {k} out of range for axis {axis} of {shape:?}"
                    );
                    d[(o * dim + k) * inner + i] += src.data()[at];
                }
            }
        }
        out
    }

    /// The adjoint of [`Tensor::index_select`] (an embedding's backward): a
    /// tensor of `shape` with slice `j` of `src` along `axis` added into slice
    /// `idx[j]` (repeated indices add up, in order).
    pub fn index_add(shape: &[usize], axis: usize, idx: &[usize], src: &Tensor) -> Tensor {
        let mut out = Tensor::zeros(shape);
        let (outer, dim, inner) = out.around(axis, "index_add");
        let mut want = shape.to_vec();
        want[axis] = idx.len();
        assert_eq!(
            src.shape(),
            &want[..],
            "index_add: source {:?} does not match {shape:?} with {} indices along axis {axis}",
            src.shape(),
            idx.len()
        );
        let d = out.data_mut();
        for o in 0..outer {
            for (j, &k) in idx.iter().enumerate() {
                assert!(
                    k < dim,
                    "index_add: index {k} out of range for axis {axis} of {shape:?}"
                );
                let from = &src.data()[(o * idx.len() + j) * inner..][..inner];
                for (a, &v) in d[(o * dim + k) * inner..][..inner].iter_mut().zip(from) {
                    *a += v;
                }
            }
        }
        out
    }

    /// Stacks equal-shaped tensors along a new axis `axis`.
    pub fn stack(parts: &[&Tensor], axis: usize) -> Tensor {
        assert!(!parts.is_empty(), "stack: no tensors");
        let unsq: Vec<Tensor> = parts.iter().map(|p| p.unsqueeze(axis)).collect();
        let refs: Vec<&Tensor> = unsq.iter().collect();
        Tensor::concat(&refs, axis)
    }

    /// Inserts a size-1 axis at `axis` (`0..=rank`).
    pub fn unsqueeze(&self, axis: usize) -> Tensor {
        assert!(
            axis <= self.rank(),
            "unsqueeze: axis {axis} out of range for shape {:?}",
            self.shape()
        );
        let mut shape = self.shape().to_vec();
        shape.insert(axis, 1);
        self.reshape(&shape)
    }

    /// Removes the size-1 axis `axis`.
    pub fn squeeze(&self, axis: usize) -> Tensor {
        assert!(
            axis < self.rank() && self.shape()[axis] == 1,
            "squeeze: axis {axis} of shape {:?} is not of size 1",
            self.shape()
        );
        let mut shape = self.shape().to_vec();
        shape.remove(axis);
        self.reshape(&shape)
    }
}
