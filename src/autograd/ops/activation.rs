//! Activations: `relu`, `tanh`, `sigmoid`, and through [`crate::tensor::kernels`]
//! `gelu` (exact, erf form), `gelu_tanh` (tanh approximation) and `silu`.
//!
//! All are elementwise over any shape. GELU and SiLU save their input and call the
//! kernel's backward maths; the others save their output, from which the derivative
//! follows directly (`tanh' = 1 - y²`, `σ' = y(1 - y)`, `relu' = [y > 0]`).

use super::elementwise::unary;
use crate::autograd::tape::{needs_grad, Var};
use crate::tensor::{kernels, Tensor};

/// `y = fwd(x)` with the kernel's backward `dx = bwd(x, dy)`; saves `x` only.
fn kernel_map(x: &Var, fwd: fn(&Tensor) -> Tensor, bwd: fn(&Tensor, &Tensor) -> Tensor) -> Var {
    let xv = x.value();
    let y = fwd(&xv);
    if !needs_grad(&[x]) {
        return Var::untracked(y);
    }
    Var::from_op(y, &[x], move |g| vec![Some(bwd(&xv, &g))])
}

impl Var {
    /// `max(x, 0)`; the gradient at exactly 0 is taken as 0.
    pub fn relu(&self) -> Var {
        unary(self, |x| x.max(0.0), |_, y| if y > 0.0 { 1.0 } else { 0.0 })
    }

    /// Hyperbolic tangent.
    pub fn tanh(&self) -> Var {
        unary(self, f32::tanh, |_, y| 1.0 - y * y)
    }

    /// Logistic sigmoid `1 / (1 + e^-x)`.
    pub fn sigmoid(&self) -> Var {
        unary(
            self,
            |x| 1.0 / (1.0 + kernels::exp(-x)),
            |_, y| y * (1.0 - y),
        )
    }

    /// GELU with the exact Gaussian CDF, `x·Φ(x)` (PyTorch's default `gelu`).
    pub fn gelu(&self) -> Var {
        kernel_map(self, kernels::gelu_erf, kernels::gelu_erf_backward)
    }

    /// GELU with the tanh approximation of `Φ` (PyTorch's `approximate="tanh"`).
    pub fn gelu_tanh(&self) -> Var {
        kernel_map(self, kernels::gelu_tanh, kernels::gelu_tanh_backward)
    }

    /// SiLU (swish), `x·σ(x)`.
    pub fn silu(&self) -> Var {
        kernel_map(self, kernels::silu, kernels::silu_backward)
    }
}

#[cfg(test)]
mod tests {
    use crate::autograd::gradcheck::{assert_gradients, away_from};
    use crate::autograd::Var;
    use crate::tensor::Tensor;

    #[test]
    fn activations() {
        let x = Tensor::randn(&[3, 7], 11).map(|v| 2.0 * v);
        let k = away_from(&x, &[0.0]);
        assert_gradients("relu", |v| v[0].relu(), &[&k]);
        assert_gradients("tanh", |v| v[0].tanh(), &[&x]);
        assert_gradients("sigmoid", |v| v[0].sigmoid(), &[&x]);
        assert_gradients("gelu", |v| v[0].gelu(), &[&x]);
        assert_gradients("gelu_tanh", |v| v[0].gelu_tanh(), &[&x]);
        assert_gradients("silu", |v| v[0].silu(), &[&x]);
    }

    #[test]
    fn values_at_known_points() {
        let x = Var::constant(Tensor::from_vec(vec![-1.0, 0.0, 1.0], &[3]));
        assert_eq!(x.relu().value().data(), &[0.0, 0.0, 1.0]);
        assert_eq!(x.sigmoid().value().data()[1], 0.5);
        // GELU(1) = Φ(1) = 0.841344746...
        assert!((x.gelu().value().data()[2] - 0.841_344_7).abs() < 1e-6);
        // SiLU(-1) = -1/(1+e) = -0.268941421...
        assert!((x.silu().value().data()[0] + 0.268_941_4).abs() < 1e-6);
    }
}
