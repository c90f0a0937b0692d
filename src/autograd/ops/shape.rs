//! Shape moves: `reshape`, `permute`, `transpose`, `narrow`, [`concat`], `index_select`.
//!
//! Values are contiguous, so every move that reorders data makes a fresh tensor; the
//! backward of each is the inverse move (inverse permutation, zero-padding for `narrow`,
//! splitting for `concat`, scatter-add for `index_select`).

use crate::autograd::tape::Var;
use crate::tensor::{numel, Tensor};

impl Var {
    /// Same data, new shape (one axis may be `usize::MAX`, "whatever is left").
    pub fn reshape(&self, shape: &[usize]) -> Var {
        let x = self.value();
        let y = x.reshape(shape);
        let old = x.shape().to_vec();
        Var::from_op(y, &[self], move |g| vec![Some(g.into_reshape(&old))])
    }

    /// Reorders axes: output axis `i` is input axis `perm[i]`.
    pub fn permute(&self, perm: &[usize]) -> Var {
        let y = self.value().permute(perm);
        let mut inv = vec![0; perm.len()];
        for (i, &p) in perm.iter().enumerate() {
            inv[p] = i;
        }
        Var::from_op(y, &[self], move |g| vec![Some(g.permute(&inv))])
    }

    /// Swaps axes `a` and `b`.
    pub fn transpose(&self, a: usize, b: usize) -> Var {
        let mut perm: Vec<usize> = (0..self.shape().len()).collect();
        perm.swap(a, b);
        self.permute(&perm)
    }

    /// Elements `start..start+len` along `axis`.
    pub fn narrow(&self, axis: usize, start: usize, len: usize) -> Var {
        let x = self.value();
        let y = x.narrow(axis, start, len);
        let shape = x.shape().to_vec();
        Var::from_op(y, &[self], move |g| {
            // Zero gradient outside the window, the output gradient inside it.
            let outer = numel(&shape[..axis]);
            let inner = numel(&shape[axis + 1..]);
            let dim = shape[axis];
            let mut out = vec![0.0f32; numel(&shape)];
            for o in 0..outer {
                let src = &g.data()[o * len * inner..(o + 1) * len * inner];
                let dst = (o * dim + start) * inner;
                out[dst..dst + len * inner].copy_from_slice(src);
            }
            vec![Some(Tensor::from_vec(out, &shape))]
        })
    }

    /// Picks entries `idx` along `axis` (an embedding lookup when `axis == 0`); entries may
    /// repeat, and the backward adds their gradients (scatter-add).
    pub fn index_select(&self, axis: usize, idx: &[usize]) -> Var {
        let x = self.value();
        let y = x.index_select(axis, idx);
        let shape = x.shape().to_vec();
        let idx = idx.to_vec();
        Var::from_op(y, &[self], move |g| {
            let outer = numel(&shape[..axis]);
            let inner = numel(&shape[axis + 1..]);
            let dim = shape[axis];
            let mut out = vec![0.0f32; numel(&shape)];
            for o in 0..outer {
                for (j, &i) in idx.iter().enumerate() {
                    let src = &g.data()[(o * idx.len() + j) * inner..][..inner];
                    let dst = &mut out[(o * dim + i) * inner..][..inner];
                    for (d, &s) in dst.iter_mut().zip(src) {
                        *d += s;
                    }
                }
            }
            vec![Some(Tensor::from_vec(out, &shape))]
        })
    }
}

/// Joins `parts` along `axis`; every other axis must agree (panics naming the shapes).
pub fn concat(parts: &[&Var], axis: usize) -> Var {
    let values: Vec<_> = parts.iter().map(|p| p.value()).collect();
    let refs: Vec<&Tensor> = values.iter().map(|v| v.as_ref()).collect();
    let y = Tensor::concat(&refs, axis);
    let lens: Vec<usize> = values.iter().map(|v| v.shape()[axis]).collect();
    let wants: Vec<bool> = parts.iter().map(|p| p.requires_grad()).collect();
    drop(refs);
    drop(values);
    Var::from_op(y, parts, move |g| {
        let mut start = 0;
        lens.iter()
            .zip(&wants)
            .map(|(&len, &want)| {
                let piece = want.then(|| g.narrow(axis, start, len));
                start += len;
                piece
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::concat;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::autograd::Var;
    use crate::tensor::Tensor;

    #[test]
    fn shape_moves() {
        let x = Tensor::randn(&[2, 3, 4], 7);
        assert_gradients("reshape", |v| v[0].reshape(&[4, usize::MAX]), &[&x]);
        assert_gradients("permute", |v| v[0].permute(&[2, 0, 1]), &[&x]);
        assert_gradients("transpose", |v| v[0].transpose(0, 2), &[&x]);
        assert_gradients("narrow", |v| v[0].narrow(1, 1, 2), &[&x]);
        assert_gradients("narrow last", |v| v[0].narrow(2, 3, 1), &[&x]);
        assert_gradients(
            "index_select repeats",
            |v| v[0].index_select(1, &[2, 0, 2, 2]),
            &[&x],
        );
        assert_gradients("embedding", |v| v[0].index_select(0, &[1, 1, 0]), &[&x]);
        let y = Tensor::randn(&[2, 5, 4], 8);
        assert_gradients("concat", |v| concat(&[&v[0], &v[1], &v[0]], 1), &[&x, &y]);
    }

    #[test]
    fn concat_skips_constants_and_values_agree() {
        let a = Var::param(Tensor::randn(&[2, 2], 1));
        let c = Var::constant(Tensor::randn(&[2, 3], 2));
        let y = concat(&[&a, &c], 1);
        assert_eq!(y.value().narrow(1, 2, 3), *c.value());
        let g = y.sum().backward();
        assert_eq!(g.get(&a).unwrap().data(), &[1.0; 4]);
        assert!(g.get(&c).is_none());
    }
}
