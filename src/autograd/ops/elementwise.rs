//! Elementwise arithmetic: `add`, `sub`, `mul`, `div` with NumPy broadcasting, scalar
//! `add_scalar` / `mul_scalar`, and the unary maps `neg`, `exp`, `log`, `sqrt`, `square`,
//! `pow`, `abs`, `clamp`.
//!
//! Broadcast rule (shared with [`crate::tensor::ops::broadcast_shape`]): trailing axes
//! align and size-1 axes stretch, so `[B, T, C] + [C]` and `[B, T, C] * [B, 1, C]` work.
//! The backward of a broadcast operand sums the gradient over the stretched axes.

use std::sync::Arc;

use super::{par_chunks, par_zip, reduce_to, zip_into};
use crate::autograd::tape::{needs_grad, Var};
use crate::tensor::{kernels, Tensor};

/// `y = f(x)` elementwise with `dy/dx = df(x, y)`; saves `x` and `y` (shared, not copied).
pub(crate) fn unary(
    x: &Var,
    f: impl Fn(f32) -> f32 + Sync,
    df: impl Fn(f32, f32) -> f32 + Sync + 'static,
) -> Var {
    let xv = x.value();
    let mut y = (*xv).clone();
    par_chunks(y.data_mut(), |_, c| c.iter_mut().for_each(|v| *v = f(*v)));
    let y = Arc::new(y);
    if !needs_grad(&[x]) {
        return Var::untracked(y);
    }
    let ys = y.clone();
    Var::from_op(y, &[x], move |mut g| {
        par_chunks(g.data_mut(), |off, c| {
            let n = c.len();
            let (xs, yv) = (&xv.data()[off..off + n], &ys.data()[off..off + n]);
            for ((gi, &xi), &yi) in c.iter_mut().zip(xs).zip(yv) {
                *gi *= df(xi, yi);
            }
        });
        vec![Some(g)]
    })
}

/// Hands the output gradient to the operands that want it, copying it only when both do.
fn split(g: Tensor, na: bool, nb: bool) -> (Option<Tensor>, Option<Tensor>) {
    match (na, nb) {
        (true, true) => (Some(g.clone()), Some(g)),
        (true, false) => (Some(g), None),
        (false, true) => (None, Some(g)),
        (false, false) => (None, None),
    }
}

impl Var {
    /// `self + other`, broadcasting.
    pub fn add(&self, other: &Var) -> Var {
        let (a, b) = (self.value(), other.value());
        let y = par_zip(&a, &b, "add", |x, y| x + y);
        let (na, nb) = (self.requires_grad(), other.requires_grad());
        let (sa, sb) = (a.shape().to_vec(), b.shape().to_vec());
        Var::from_op(y, &[self, other], move |g| {
            let (ga, gb) = split(g, na, nb);
            vec![ga.map(|g| reduce_to(g, &sa)), gb.map(|g| reduce_to(g, &sb))]
        })
    }

    /// `self - other`, broadcasting.
    pub fn sub(&self, other: &Var) -> Var {
        let (a, b) = (self.value(), other.value());
        let y = par_zip(&a, &b, "sub", |x, y| x - y);
        let (na, nb) = (self.requires_grad(), other.requires_grad());
        let (sa, sb) = (a.shape().to_vec(), b.shape().to_vec());
        Var::from_op(y, &[self, other], move |g| {
            let (ga, gb) = split(g, na, nb);
            let gb = gb.map(|mut g| {
                g.data_mut().iter_mut().for_each(|v| *v = -*v);
                reduce_to(g, &sb)
            });
            vec![ga.map(|g| reduce_to(g, &sa)), gb]
        })
    }

    /// `self * other`, broadcasting.
    pub fn mul(&self, other: &Var) -> Var {
        let (a, b) = (self.value(), other.value());
        let y = par_zip(&a, &b, "mul", |x, y| x * y);
        let (na, nb) = (self.requires_grad(), other.requires_grad());
        Var::from_op(y, &[self, other], move |g| {
            let (ga, gb) = split(g, na, nb);
            let ga = ga.map(|mut ga| {
                zip_into(&mut ga, &b, "mul backward", |g, b| g * b);
                reduce_to(ga, a.shape())
            });
            let gb = gb.map(|mut gb| {
                zip_into(&mut gb, &a, "mul backward", |g, a| g * a);
                reduce_to(gb, b.shape())
            });
            vec![ga, gb]
        })
    }

    /// `self / other`, broadcasting.
    pub fn div(&self, other: &Var) -> Var {
        let (a, b) = (self.value(), other.value());
        let y = Arc::new(par_zip(&a, &b, "div", |x, y| x / y));
        let (na, nb) = (self.requires_grad(), other.requires_grad());
        let ys = y.clone();
        Var::from_op(y, &[self, other], move |g| {
            // d(a/b)/da = 1/b;  d(a/b)/db = -a/b² = -y/b.
            let (ga, gb) = split(g, na, nb);
            let ga = ga.map(|mut ga| {
                zip_into(&mut ga, &b, "div backward", |g, b| g / b);
                reduce_to(ga, a.shape())
            });
            let gb = gb.map(|mut gb| {
                for (gi, &yi) in gb.data_mut().iter_mut().zip(ys.data()) {
                    *gi *= -yi;
                }
                zip_into(&mut gb, &b, "div backward", |g, b| g / b);
                reduce_to(gb, b.shape())
            });
            vec![ga, gb]
        })
    }

    /// `self + s`.
    pub fn add_scalar(&self, s: f32) -> Var {
        let y = self.value().map(|x| x + s);
        Var::from_op(y, &[self], |g| vec![Some(g)])
    }

    /// `self * s`.
    pub fn mul_scalar(&self, s: f32) -> Var {
        let y = self.value().map(|x| x * s);
        Var::from_op(y, &[self], move |mut g| {
            g.data_mut().iter_mut().for_each(|v| *v *= s);
            vec![Some(g)]
        })
    }

    /// `-self`.
    pub fn neg(&self) -> Var {
        let y = self.value().map(|x| -x);
        Var::from_op(y, &[self], |mut g| {
            g.data_mut().iter_mut().for_each(|v| *v = -*v);
            vec![Some(g)]
        })
    }

    /// `e^self` (the vectorisable [`kernels::exp`], a few ulps from the correctly rounded value).
    pub fn exp(&self) -> Var {
        unary(self, kernels::exp, |_, y| y)
    }

    /// Natural logarithm.
    pub fn log(&self) -> Var {
        unary(self, f32::ln, |x, _| 1.0 / x)
    }

    /// Square root.
    pub fn sqrt(&self) -> Var {
        unary(self, f32::sqrt, |_, y| 0.5 / y)
    }

    /// `self²`.
    pub fn square(&self) -> Var {
        unary(self, |x| x * x, |x, _| 2.0 * x)
    }

    /// `self^p` for a constant exponent `p`.
    pub fn pow(&self, p: f32) -> Var {
        unary(self, move |x| x.powf(p), move |x, _| p * x.powf(p - 1.0))
    }

    /// `|self|`; the gradient at exactly 0 is taken as 0.
    pub fn abs(&self) -> Var {
        unary(self, f32::abs, |x, _| {
            if x > 0.0 {
                1.0
            } else if x < 0.0 {
                -1.0
            } else {
                0.0
            }
        })
    }

    /// `min(max(self, lo), hi)`; the gradient passes only where `lo < self < hi`.
    pub fn clamp(&self, lo: f32, hi: f32) -> Var {
        assert!(lo <= hi, "clamp: lo {lo} > hi {hi}");
        unary(
            self,
            move |x| x.clamp(lo, hi),
            move |x, _| if x > lo && x < hi { 1.0 } else { 0.0 },
        )
    }
}

#[cfg(test)]
mod tests {
    use crate::autograd::gradcheck::{assert_gradients, away_from, positive};
    use crate::tensor::Tensor;

    #[test]
    fn binary_ops_with_broadcast() {
        let shapes: [(&[usize], &[usize]); 4] = [
            (&[2, 3, 4], &[2, 3, 4]),
            (&[2, 3, 4], &[4]),
            (&[2, 3, 4], &[2, 1, 4]),
            (&[3, 1], &[2, 1, 5]),
        ];
        for (i, (sa, sb)) in shapes.iter().enumerate() {
            let a = Tensor::randn(sa, 10 + i as u64);
            let b = positive(&Tensor::randn(sb, 20 + i as u64));
            assert_gradients("add", |v| v[0].add(&v[1]), &[&a, &b]);
            assert_gradients("sub", |v| v[0].sub(&v[1]), &[&a, &b]);
            assert_gradients("mul", |v| v[0].mul(&v[1]), &[&a, &b]);
            assert_gradients("div", |v| v[0].div(&v[1]), &[&a, &b]);
            // The broadcast operand on the left as well.
            assert_gradients(
                "div (b/a)",
                |v| v[1].div(&v[0].abs().add_scalar(0.5)),
                &[&a, &b],
            );
        }
    }

    /// Random broadcast pairs: `b` is a suffix of `a`'s shape with some axes set to 1, on
    /// either side of the op.
    #[test]
    fn binary_ops_on_random_broadcast_shapes() {
        let mut rng = crate::tensor::SeededRng::new(77);
        for trial in 0..6u64 {
            let rank = 1 + rng.below(3);
            let sa: Vec<usize> = (0..rank).map(|_| 1 + rng.below(4)).collect();
            let keep = rng.below(rank + 1);
            let sb: Vec<usize> = sa[rank - keep..]
                .iter()
                .map(|&d| if rng.below(3) == 0 { 1 } else { d })
                .collect();
            let a = Tensor::randn(&sa, 100 + trial);
            let b = positive(&Tensor::randn(&sb, 200 + trial));
            let (x, y) = if trial % 2 == 0 { (&a, &b) } else { (&b, &a) };
            let y = positive(y);
            let name = format!("{:?} op {:?}", x.shape(), y.shape());
            assert_gradients(&format!("add {name}"), |v| v[0].add(&v[1]), &[x, &y]);
            assert_gradients(&format!("mul {name}"), |v| v[0].mul(&v[1]), &[x, &y]);
            assert_gradients(&format!("div {name}"), |v| v[0].div(&v[1]), &[x, &y]);
        }
    }

    #[test]
    fn unary_ops() {
        let x = Tensor::randn(&[3, 5], 3);
        let p = positive(&x);
        let k = away_from(&x, &[0.0, -0.5, 0.7]);
        assert_gradients("add_scalar", |v| v[0].add_scalar(1.5), &[&x]);
        assert_gradients("mul_scalar", |v| v[0].mul_scalar(-2.5), &[&x]);
        assert_gradients("neg", |v| v[0].neg(), &[&x]);
        assert_gradients("exp", |v| v[0].exp(), &[&x]);
        assert_gradients("square", |v| v[0].square(), &[&x]);
        assert_gradients("log", |v| v[0].log(), &[&p]);
        assert_gradients("sqrt", |v| v[0].sqrt(), &[&p]);
        assert_gradients("pow", |v| v[0].pow(1.7), &[&p]);
        assert_gradients("pow int", |v| v[0].pow(3.0), &[&x]);
        assert_gradients("abs", |v| v[0].abs(), &[&k]);
        assert_gradients("clamp", |v| v[0].clamp(-0.5, 0.7), &[&k]);
    }

    #[test]
    fn values_match_scalar_maths() {
        let a = crate::autograd::Var::constant(Tensor::from_vec(vec![1.0, -2.0, 4.0], &[3]));
        assert_eq!(a.abs().value().data(), &[1.0, 2.0, 4.0]);
        assert_eq!(a.clamp(-1.0, 2.0).value().data(), &[1.0, -1.0, 2.0]);
        assert_eq!(a.square().value().data(), &[1.0, 4.0, 16.0]);
        assert_eq!(a.abs().sqrt().value().data()[2], 2.0);
    }
}
