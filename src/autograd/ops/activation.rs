//! Activations: `relu`, `tanh`, `sigmoid`, and through [`crate::tensor::kernels`]
//! `gelu` (exact, erf form), `gelu_tanh` (tanh approximation) and `silu`.
//!
//! All are elementwise over any shape. In training GELU and SiLU compute their value and
//! their derivative `f'(x)` in one kernel pass (sharing the `erf`, `tanh` or sigmoid) and
//! save only `f'(x)`, so the backward is one product `dx = dy ⊙ f'(x)` done in place on
//! the output gradient; the bits are those of the kernel's separate backward. The others
//! save their output, from which the derivative follows directly (`tanh' = 1 - y²`,
//! `σ' = y(1 - y)`, `relu' = [y > 0]`).

use super::elementwise::unary;
use super::par_chunks;
use crate::autograd::tape::{needs_grad, Var};
use crate::tensor::{kernels, Tensor};

/// The value kernel `fwd(x, y)` and the value-and-derivative kernel `both(x, y, dydx)`
/// of one activation.
type Kernels = (fn(&[f32], &mut [f32]), fn(&[f32], &mut [f32], &mut [f32]));

/// `y = f(x)` through the kernels `(fwd, both)`: the value alone when no gradient is
/// wanted, otherwise the value and `f'(x)`, which is all the backward needs.
fn kernel_map(x: &Var, (fwd, both): Kernels) -> Var {
    let xv = x.value();
    let mut y = Tensor::zeros(xv.shape());
    if !needs_grad(&[x]) {
        fwd(xv.data(), y.data_mut());
        return Var::untracked(y);
    }
    let mut dydx = Tensor::zeros(xv.shape());
    both(xv.data(), y.data_mut(), dydx.data_mut());
    drop(xv);
    Var::from_op(y, &[x], move |mut g| {
        let d = dydx.data();
        par_chunks(g.data_mut(), |off, c| {
            let n = c.len();
            for (gi, &di) in c.iter_mut().zip(&d[off..off + n]) {
                *gi *= di;
            }
        });
        vec![Some(g)]
    })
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
        kernel_map(
            self,
            (kernels::gelu_erf_slice, kernels::gelu_erf_with_grad_slice),
        )
    }

    /// GELU with the tanh approximation of `Φ` (PyTorch's `approximate="tanh"`).
    pub fn gelu_tanh(&self) -> Var {
        kernel_map(
            self,
            (kernels::gelu_tanh_slice, kernels::gelu_tanh_with_grad_slice),
        )
    }

    /// SiLU (swish), `x·σ(x)`.
    pub fn silu(&self) -> Var {
        kernel_map(self, (kernels::silu_slice, kernels::silu_with_grad_slice))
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
    fn saved_derivative_gives_the_bits_of_the_separate_backward() {
        use crate::tensor::kernels;
        let x = Tensor::randn(&[64, 600], 12).map(|v| 3.0 * v);
        let dy = Tensor::randn(&[64, 600], 13);
        type Case = (
            fn(&Var) -> Var,
            fn(&[f32], &mut [f32]),
            fn(&[f32], &[f32], &mut [f32]),
        );
        let cases: [Case; 3] = [
            (
                Var::gelu,
                kernels::gelu_erf_slice,
                kernels::gelu_erf_backward_slice,
            ),
            (
                Var::gelu_tanh,
                kernels::gelu_tanh_slice,
                kernels::gelu_tanh_backward_slice,
            ),
            (Var::silu, kernels::silu_slice, kernels::silu_backward_slice),
        ];
        for (op, fwd, bwd) in cases {
            let v = Var::param(x.clone());
            let y = op(&v);
            let mut want_y = vec![0.0; x.numel()];
            fwd(x.data(), &mut want_y);
            assert_eq!(y.value().data(), &want_y[..]);
            let g = y.backward_with(dy.clone());
            let mut want = vec![0.0; x.numel()];
            bwd(x.data(), dy.data(), &mut want);
            assert_eq!(g.get(&v).unwrap().data(), &want[..]);
        }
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
