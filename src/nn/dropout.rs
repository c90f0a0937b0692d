//! `Dropout`: zero each element with probability `p` in training, scale the
//! rest by `1/(1 − p)`; the identity in evaluation.
//!
//! The mask comes from the counter-based stream of [`Var::dropout`], seeded by
//! the forward context ([`Ctx::next_seed`]), so the same step seed gives the
//! same masks whatever the thread count.

use super::module::Ctx;
use crate::autograd::Var;

/// A dropout layer (no parameters).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dropout {
    /// Probability of zeroing an element, in `[0, 1)`.
    pub p: f32,
}

impl Dropout {
    /// Dropout with probability `p`. Panics unless `0 ≤ p < 1`.
    pub fn new(p: f32) -> Dropout {
        assert!((0.0..1.0).contains(&p), "Dropout: p = {p} is not in [0, 1)");
        Dropout { p }
    }

    /// The probability to use in this pass: `p` in training, 0 in evaluation.
    pub fn active_p(&self, ctx: &Ctx) -> f32 {
        if ctx.is_training() {
            self.p
        } else {
            0.0
        }
    }

    /// Applies dropout to `x` (any shape) in training mode; returns `x` otherwise.
    pub fn forward(&self, ctx: &Ctx, x: &Var) -> Var {
        if self.active_p(ctx) == 0.0 {
            return x.clone();
        }
        x.dropout(self.p, ctx.next_seed())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::Tensor;

    #[test]
    fn identity_in_eval_and_reproducible_masks_in_training() {
        let d = Dropout::new(0.5);
        let x = Var::constant(Tensor::ones(&[1000]));
        assert_eq!(*d.forward(&Ctx::eval(), &x).value(), *x.value());
        let a = d.forward(&Ctx::train(3), &x).value();
        let b = d.forward(&Ctx::train(3), &x).value();
        assert_eq!(*a, *b);
        let kept = a.data().iter().filter(|&&v| v != 0.0).count();
        assert!((400..600).contains(&kept), "{kept}");
        assert!(a.data().iter().all(|&v| v == 0.0 || v == 2.0));
        // Two calls within one pass draw different masks.
        let ctx = Ctx::train(3);
        let (m1, m2) = (d.forward(&ctx, &x).value(), d.forward(&ctx, &x).value());
        assert_ne!(*m1, *m2);
    }
}
