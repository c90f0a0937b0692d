//! Reductions: `sum` / `mean` of all elements (to a rank-0 value) and along one axis.
//!
//! Layout: an input of shape `[O, L, I]` around `axis` (O = product of the axes before it,
//! L = its length, I = product of the axes after it) reduces to `[O, I]` (or `[O, 1, I]`
//! with `keepdim`). The backward spreads each output gradient back over the L entries.

use crate::autograd::tape::Var;
use crate::tensor::{numel, Tensor};

fn around(shape: &[usize], axis: usize, op: &str) -> (usize, usize, usize) {
    assert!(
        axis < shape.len(),
        "{op}: axis {axis} out of range for shape {shape:?}"
    );
    (
        numel(&shape[..axis]),
        shape[axis],
        numel(&shape[axis + 1..]),
    )
}

/// `g[O, I]` spread to `[O, L, I]`, times `scale`.
fn spread(g: &Tensor, shape: &[usize], axis: usize, scale: f32) -> Tensor {
    let (outer, len, inner) = around(shape, axis, "reduce backward");
    let mut out = Vec::with_capacity(outer * len * inner);
    for o in 0..outer {
        let row = &g.data()[o * inner..(o + 1) * inner];
        for _ in 0..len {
            out.extend(row.iter().map(|&v| v * scale));
        }
    }
    Tensor::from_vec(out, shape)
}

impl Var {
    /// Sum of all elements, as a rank-0 value.
    pub fn sum(&self) -> Var {
        let x = self.value();
        let shape = x.shape().to_vec();
        let y = Tensor::scalar(x.sum_all());
        Var::from_op(y, &[self], move |g| {
            vec![Some(Tensor::full(&shape, g.item()))]
        })
    }

    /// Mean of all elements, as a rank-0 value.
    pub fn mean(&self) -> Var {
        let x = self.value();
        let shape = x.shape().to_vec();
        let n = x.numel().max(1) as f32;
        let y = Tensor::scalar(x.sum_all() / n);
        Var::from_op(y, &[self], move |g| {
            vec![Some(Tensor::full(&shape, g.item() / n))]
        })
    }

    /// Sum along `axis` (kept as size 1 when `keepdim`).
    pub fn sum_axis(&self, axis: usize, keepdim: bool) -> Var {
        let x = self.value();
        let shape = x.shape().to_vec();
        let y = x.sum_axis(axis, keepdim);
        Var::from_op(y, &[self], move |g| {
            vec![Some(spread(&g, &shape, axis, 1.0))]
        })
    }

    /// Mean along `axis` (kept as size 1 when `keepdim`).
    pub fn mean_axis(&self, axis: usize, keepdim: bool) -> Var {
        let x = self.value();
        let shape = x.shape().to_vec();
        let (_, len, _) = around(&shape, axis, "mean_axis");
        let scale = 1.0 / len.max(1) as f32;
        let mut y = x.sum_axis(axis, keepdim);
        y.data_mut().iter_mut().for_each(|v| *v *= scale);
        Var::from_op(y, &[self], move |g| {
            vec![Some(spread(&g, &shape, axis, scale))]
        })
    }
}

#[cfg(test)]
mod tests {
    use crate::autograd::gradcheck::assert_gradients;
    use crate::tensor::Tensor;

    #[test]
    fn sums_and_means() {
        let x = Tensor::randn(&[2, 3, 4], 5);
        assert_gradients("sum", |v| v[0].sum(), &[&x]);
        assert_gradients("mean", |v| v[0].mean(), &[&x]);
        for axis in 0..3 {
            for keep in [false, true] {
                assert_gradients("sum_axis", |v| v[0].sum_axis(axis, keep), &[&x]);
                assert_gradients("mean_axis", |v| v[0].mean_axis(axis, keep), &[&x]);
            }
        }
        let mut rng = crate::tensor::SeededRng::new(9);
        for trial in 0..4u64 {
            let shape: Vec<usize> = (0..1 + rng.below(3)).map(|_| 1 + rng.below(4)).collect();
            let axis = rng.below(shape.len());
            let t = Tensor::randn(&shape, trial);
            assert_gradients(
                "random sum_axis",
                |v| v[0].sum_axis(axis, trial % 2 == 0),
                &[&t],
            );
            assert_gradients(
                "random mean_axis",
                |v| v[0].mean_axis(axis, trial % 2 == 1),
                &[&t],
            );
        }
        let m = crate::autograd::Var::constant(x.clone()).mean_axis(1, false);
        assert_eq!(m.shape(), &[2, 4]);
        let want = (x.data()[1] + x.data()[5] + x.data()[9]) / 3.0;
        assert!((m.value().data()[1] - want).abs() < 1e-6);
    }
}
