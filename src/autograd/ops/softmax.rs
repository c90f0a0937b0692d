//! Softmax and log-softmax over the last axis, optionally masked.
//!
//! Layout: input `[.., C]`; an additive mask (`-inf` hides a position) whose shape, leading
//! ones dropped, is a trailing part of the input's (a `[Tq, Tk]` mask over `[B, heads, Tq,
//! Tk]` scores). A row with every position hidden gives zeros from softmax. The maths live in
//! [`crate::tensor::kernels`]; the backward is `dx = y ⊙ (dy - ⟨dy, y⟩)` for softmax and
//! `dx = dy - softmax(x)·Σdy` for log-softmax, both from the saved output.

use std::sync::Arc;

use crate::autograd::tape::{needs_grad, Var};
use crate::tensor::{kernels, Tensor};

fn row_op(
    x: &Var,
    mask: Option<&Tensor>,
    fwd: fn(&Tensor) -> Tensor,
    fwd_masked: fn(&Tensor, &Tensor) -> Tensor,
    bwd: fn(&Tensor, &Tensor) -> Tensor,
) -> Var {
    let xv = x.value();
    let y = Arc::new(match mask {
        Some(m) => fwd_masked(&xv, m),
        None => fwd(&xv),
    });
    if !needs_grad(&[x]) {
        return Var::untracked(y);
    }
    let ys = y.clone();
    Var::from_op(y, &[x], move |g| vec![Some(bwd(&ys, &g))])
}

impl Var {
    /// Softmax over the last axis.
    pub fn softmax(&self) -> Var {
        row_op(
            self,
            None,
            kernels::softmax,
            kernels::softmax_masked,
            kernels::softmax_backward,
        )
    }

    /// Softmax over the last axis of `self + mask` (see the module docs for the mask's shape).
    pub fn softmax_masked(&self, mask: &Tensor) -> Var {
        row_op(
            self,
            Some(mask),
            kernels::softmax,
            kernels::softmax_masked,
            kernels::softmax_backward,
        )
    }

    /// Log-softmax over the last axis.
    pub fn log_softmax(&self) -> Var {
        row_op(
            self,
            None,
            kernels::log_softmax,
            kernels::log_softmax_masked,
            kernels::log_softmax_backward,
        )
    }

    /// Log-softmax over the last axis of `self + mask`. Hidden positions give `-inf`.
    pub fn log_softmax_masked(&self, mask: &Tensor) -> Var {
        row_op(
            self,
            Some(mask),
            kernels::log_softmax,
            kernels::log_softmax_masked,
            kernels::log_softmax_backward,
        )
    }
}

#[cfg(test)]
mod tests {
    use crate::autograd::gradcheck::assert_gradients;
    use crate::autograd::Var;
    use crate::tensor::Tensor;

    fn mask(shape: &[usize], hide: &[usize], value: f32) -> Tensor {
        let mut m = Tensor::randn(shape, 99).map(|v| 0.3 * v);
        for &i in hide {
            m.data_mut()[i] = value;
        }
        m
    }

    #[test]
    fn softmax_plain_and_masked() {
        let x = Tensor::randn(&[2, 3, 5], 3);
        assert_gradients("softmax", |v| v[0].softmax(), &[&x]);
        assert_gradients("log_softmax", |v| v[0].log_softmax(), &[&x]);
        // A [3, 5] mask over [2, 3, 5], with -inf entries; all of row 2 hidden for softmax.
        let m = mask(&[3, 5], &[1, 7, 10, 11, 12, 13, 14], f32::NEG_INFINITY);
        assert_gradients("softmax masked", |v| v[0].softmax_masked(&m), &[&x]);
        let y = Var::constant(x.clone()).softmax_masked(&m);
        assert_eq!(
            y.value().data()[10..15],
            [0.0; 5],
            "fully hidden row is zeros"
        );
        assert_eq!(y.value().data()[1], 0.0);
        // log_softmax with finite large negatives (an -inf output cannot be weighted).
        let m2 = mask(&[1, 5], &[2], -30.0);
        assert_gradients(
            "log_softmax masked",
            |v| v[0].log_softmax_masked(&m2),
            &[&x],
        );
    }
}
