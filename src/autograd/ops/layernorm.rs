//! Layer normalisation over the last axis, fused: one pass forward (saving each row's
//! mean and reciprocal standard deviation) and one pass backward, with optional affine
//! `gamma` / `beta`.
//!
//! Layout: `x` is `[.., C]` (R rows of C); `gamma`, `beta` are `[C]`. Forward
//! `y = (x - μ)·rstd·γ + β` with `rstd = 1/√(σ² + ε)` (biased variance, as PyTorch).
//! The maths are [`crate::tensor::kernels::layer_norm_rows`] and
//! [`crate::tensor::kernels::layer_norm_backward_rows`].

use crate::autograd::tape::{needs_grad, Var};
use crate::tensor::{kernels, Tensor};

impl Var {
    /// Layer norm over the last axis with optional `gamma` (scale) and `beta` (shift).
    pub fn layer_norm(&self, gamma: Option<&Var>, beta: Option<&Var>, eps: f32) -> Var {
        let xv = self.value();
        let gv = gamma.map(|g| g.value());
        let bv = beta.map(|b| b.value());
        let (y, mean, rstd) = kernels::layer_norm_with_stats(
            &xv,
            gv.as_ref().map(|g| g.data()),
            bv.as_ref().map(|b| b.data()),
            eps,
        );
        let mut inputs = vec![self];
        inputs.extend(gamma);
        inputs.extend(beta);
        if !needs_grad(&inputs) {
            return Var::untracked(y);
        }
        let nx = self.requires_grad();
        let ng = gamma.is_some_and(|g| g.requires_grad());
        let nb = beta.is_some_and(|b| b.requires_grad());
        let has_beta = beta.is_some();
        Var::from_op(y, &inputs, move |g| {
            let c = xv.shape()[xv.rank() - 1];
            let mut dx = Tensor::zeros(xv.shape());
            let mut dgamma = ng.then(|| Tensor::zeros(&[c]));
            let mut dbeta = nb.then(|| Tensor::zeros(&[c]));
            kernels::layer_norm_backward_rows(
                xv.data(),
                gv.as_ref().map(|g| g.data()),
                &mean,
                &rstd,
                g.data(),
                dx.data_mut(),
                dgamma.as_mut().map(|t| t.data_mut()),
                dbeta.as_mut().map(|t| t.data_mut()),
                c,
            );
            let mut out = vec![nx.then_some(dx)];
            if gv.is_some() {
                out.push(dgamma);
            }
            if has_beta {
                out.push(dbeta);
            }
            out
        })
    }
}

#[cfg(test)]
mod tests {
    use crate::autograd::gradcheck::assert_gradients;
    use crate::tensor::Tensor;

    #[test]
    fn layer_norm_with_and_without_affine() {
        let x = Tensor::randn(&[2, 3, 6], 21);
        let g = Tensor::randn(&[6], 22).map(|v| 1.0 + 0.5 * v);
        let b = Tensor::randn(&[6], 23);
        assert_gradients("layer_norm", |v| v[0].layer_norm(None, None, 1e-5), &[&x]);
        assert_gradients(
            "layer_norm affine",
            |v| v[0].layer_norm(Some(&v[1]), Some(&v[2]), 1e-5),
            &[&x, &g, &b],
        );
        assert_gradients(
            "layer_norm gamma only",
            |v| v[0].layer_norm(Some(&v[1]), None, 1e-5),
            &[&x, &g],
        );
    }
}
