//! Losses, each reduced to a rank-0 mean over all elements and fused (one pass forward,
//! one pass backward, nothing saved but the inputs):
//!
//! - `mse(p, t)   = mean((p - t)²)`
//! - `l1(p, t)    = mean(|p - t|)`
//! - `huber(p, t, δ) = mean(½d² if |d| ≤ δ else δ(|d| - ½δ))`, `d = p - t` (PyTorch's
//!   `HuberLoss`; with δ = 1 it equals `smooth_l1`)
//! - `kl_standard_normal(μ, log σ²) = mean(½(μ² + σ² - 1 - log σ²))`, the KL divergence of
//!   `N(μ, σ²)` from `N(0, I)` per latent element (Eq. 3's regulariser; multiply by the
//!   latent width for the per-sample sum).
//!
//! `pred`, `target` (and `mu`, `logvar`) must have the same shape; either side may want a
//! gradient.

use crate::autograd::tape::Var;
use crate::tensor::Tensor;

fn same_shape(op: &str, a: &Var, b: &Var) {
    assert_eq!(
        a.shape(),
        b.shape(),
        "{op}: shapes {:?} and {:?} differ",
        a.shape(),
        b.shape()
    );
}

/// A mean over `d = a - b` of `f(d)` with derivative `df(d)`.
fn mean_of_diff(
    op: &str,
    a: &Var,
    b: &Var,
    f: impl Fn(f32) -> f64,
    df: impl Fn(f32) -> f32 + 'static,
) -> Var {
    same_shape(op, a, b);
    let (av, bv) = (a.value(), b.value());
    let n = av.numel().max(1);
    let total: f64 = av
        .data()
        .iter()
        .zip(bv.data())
        .map(|(&x, &y)| f(x - y))
        .sum();
    let y = Tensor::scalar((total / n as f64) as f32);
    let (na, nb) = (a.requires_grad(), b.requires_grad());
    Var::from_op(y, &[a, b], move |g| {
        let s = g.item() / n as f32;
        let d: Vec<f32> = av
            .data()
            .iter()
            .zip(bv.data())
            .map(|(&x, &y)| s * df(x - y))
            .collect();
        let ga = Tensor::from_vec(d, av.shape());
        let gb = nb.then(|| ga.map(|v| -v));
        vec![na.then_some(ga), gb]
    })
}

impl Var {
    /// Mean squared error against `target`.
    pub fn mse(&self, target: &Var) -> Var {
        mean_of_diff(
            "mse",
            self,
            target,
            |d| (d as f64) * (d as f64),
            |d| 2.0 * d,
        )
    }

    /// Mean absolute error against `target` (gradient 0 where equal).
    pub fn l1(&self, target: &Var) -> Var {
        mean_of_diff(
            "l1",
            self,
            target,
            |d| d.abs() as f64,
            |d| {
                if d > 0.0 {
                    1.0
                } else if d < 0.0 {
                    -1.0
                } else {
                    0.0
                }
            },
        )
    }

    /// Huber loss with threshold `delta` against `target`.
    pub fn huber(&self, target: &Var, delta: f32) -> Var {
        assert!(delta > 0.0, "huber: delta {delta} must be positive");
        mean_of_diff(
            "huber",
            self,
            target,
            move |d| {
                let (d, delta) = (d.abs() as f64, delta as f64);
                if d <= delta {
                    0.5 * d * d
                } else {
                    delta * (d - 0.5 * delta)
                }
            },
            move |d| d.clamp(-delta, delta),
        )
    }

    /// KL divergence of `N(self, exp(logvar))` from `N(0, I)`, averaged over elements
    /// (`self` is the mean μ).
    pub fn kl_standard_normal(&self, logvar: &Var) -> Var {
        same_shape("kl_standard_normal", self, logvar);
        let (mu, lv) = (self.value(), logvar.value());
        let n = mu.numel().max(1);
        let total: f64 = mu
            .data()
            .iter()
            .zip(lv.data())
            .map(|(&m, &l)| 0.5 * ((m as f64).powi(2) + (l as f64).exp() - 1.0 - l as f64))
            .sum();
        let y = Tensor::scalar((total / n as f64) as f32);
        let (nm, nl) = (self.requires_grad(), logvar.requires_grad());
        Var::from_op(y, &[self, logvar], move |g| {
            let s = g.item() / n as f32;
            // d/dμ = μ;  d/dlogvar = ½(e^logvar - 1).
            let gm = nm.then(|| mu.map(|m| s * m));
            let gl = nl.then(|| lv.map(|l| s * 0.5 * (l.exp() - 1.0)));
            vec![gm, gl]
        })
    }
}

#[cfg(test)]
mod tests {
    use crate::autograd::gradcheck::{assert_gradients, away_from};
    use crate::autograd::Var;
    use crate::tensor::Tensor;

    #[test]
    fn losses() {
        let p = Tensor::randn(&[3, 4], 1);
        let t = Tensor::randn(&[3, 4], 2);
        // Keep differences away from the kinks of l1 (0) and huber (±δ).
        let d = away_from(&p.sub(&t), &[0.0, -0.5, 0.5]);
        let p = t.add(&d);
        assert_gradients("mse", |v| v[0].mse(&v[1]), &[&p, &t]);
        assert_gradients("l1", |v| v[0].l1(&v[1]), &[&p, &t]);
        assert_gradients("huber", |v| v[0].huber(&v[1], 0.5), &[&p, &t]);
        let lv = Tensor::randn(&[3, 4], 3).map(|v| 0.5 * v);
        assert_gradients("kl", |v| v[0].kl_standard_normal(&v[1]), &[&p, &lv]);
    }

    #[test]
    fn loss_values() {
        let p = Var::constant(Tensor::from_vec(vec![0.0, 3.0], &[2]));
        let t = Var::constant(Tensor::zeros(&[2]));
        assert_eq!(p.mse(&t).value().item(), 4.5);
        assert_eq!(p.l1(&t).value().item(), 1.5);
        // δ = 1: 0 and 1·(3 - ½) = 2.5, mean 1.25.
        assert_eq!(p.huber(&t, 1.0).value().item(), 1.25);
        // μ = 0, logvar = 0 is N(0, 1) itself.
        assert_eq!(t.kl_standard_normal(&t).value().item(), 0.0);
    }
}
