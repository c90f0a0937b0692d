//! Gradient audit by central finite differences.
//!
//! The check reduces an op's output to a scalar with fixed random weights,
//! `L(x) = Σᵢ rᵢ · fᵢ(x)`, so that every output element and every input element is
//! exercised by one backward pass (seeded with `r`). For each input element it then
//! estimates `∂L/∂xⱼ` numerically and compares.
//!
//! Our ops run in `f32`, so the estimate has to fight round-off: a plain central difference
//! with step `h` has truncation error `O(h²)` and round-off `O(ulp(f)/h)`. We use a fairly
//! large step (`h = 1e-2` by default), accumulate `L` in `f64` from the `f32` outputs, divide
//! by the step that was actually representable (`(x+h) - (x-h)` in `f32`), and remove the
//! `h²` term by Richardson extrapolation, `(4·D(h/2) - D(h)) / 3`, whose error is `O(h⁴)`.
//! That leaves numerical estimates good to about 1e-4 relative, so the default tolerance
//! (2e-3 relative to each element plus 1e-3 of the largest gradient) catches a backward
//! that is off by 1% (see the planted-bug tests), while round-off cannot fail a correct op.
//! An absolute floor derived from the output's magnitude (the expected round-off of the
//! difference quotient) keeps gradients that are exactly zero in theory (a key bias under
//! softmax) from failing on noise.
//! Inputs must stay further than `h` from kinks (`abs`, `relu`, `clamp`): see [`away_from`].

use crate::autograd::tape::{no_grad, Var};
use crate::tensor::Tensor;

/// Step and tolerances of a gradient check.
#[derive(Clone, Copy, Debug)]
pub struct Tolerance {
    /// Finite-difference step `h` (the extrapolation also uses `h/2`).
    pub eps: f32,
    /// Allowed error relative to each numerical gradient element.
    pub rtol: f64,
    /// Allowed error relative to the largest numerical gradient element of that input.
    pub atol: f64,
}

impl Default for Tolerance {
    fn default() -> Tolerance {
        Tolerance {
            eps: 1e-2,
            rtol: 2e-3,
            atol: 1e-3,
        }
    }
}

/// Where a check was closest to (or past) its tolerance.
#[derive(Clone, Debug)]
pub struct Report {
    /// Largest `|analytic - numeric| / allowed` over all elements (≤ 1 passes).
    pub worst_ratio: f64,
    /// Input index, element index, analytic and numerical gradient at the worst element.
    pub worst: (usize, usize, f64, f64),
    /// Number of input elements checked.
    pub checked: usize,
}

fn weighted_sum(out: &Tensor, r: &Tensor) -> f64 {
    out.data()
        .iter()
        .zip(r.data())
        .map(|(&o, &w)| o as f64 * w as f64)
        .sum()
}

/// Compares the backward of `f` against finite differences at `inputs` (all treated as
/// parameters). Returns the report, or an error naming the worst element when any element
/// is outside the tolerance or not finite.
pub fn check_gradients(
    f: impl Fn(&[Var]) -> Var,
    inputs: &[&Tensor],
    tol: Tolerance,
) -> Result<Report, String> {
    let params: Vec<Var> = inputs.iter().map(|&t| Var::param(t.clone())).collect();
    let out = f(&params);
    let r = Tensor::randn(out.shape(), 0x6EAD_C0DE ^ out.numel() as u64);
    // Round-off floor: each f32 output carries about one ulp of noise, so a difference
    // quotient of L with step h carries about Σ|rᵢ·fᵢ|·ε/h; the extrapolation roughly
    // triples it. Errors below ten times that are noise, not a wrong backward.
    let magnitude: f64 = out
        .value()
        .data()
        .iter()
        .zip(r.data())
        .map(|(&o, &w)| (o as f64 * w as f64).abs())
        .sum();
    let floor = 10.0 * f32::EPSILON as f64 * magnitude / tol.eps as f64;
    let grads = out.backward_with(r.clone());
    let eval = |j: usize, e: usize, x: f32| -> f64 {
        let vars: Vec<Var> = inputs
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                let mut t = t.clone();
                if i == j {
                    t.data_mut()[e] = x;
                }
                Var::constant(t)
            })
            .collect();
        no_grad(|| weighted_sum(&f(&vars).value(), &r))
    };
    let diff = |j: usize, e: usize, h: f32| -> f64 {
        let x = inputs[j].data()[e];
        let (xp, xm) = (x + h, x - h);
        (eval(j, e, xp) - eval(j, e, xm)) / (xp as f64 - xm as f64)
    };
    let mut report = Report {
        worst_ratio: 0.0,
        worst: (0, 0, 0.0, 0.0),
        checked: 0,
    };
    for (j, input) in inputs.iter().enumerate() {
        let numeric: Vec<f64> = (0..input.numel())
            .map(|e| {
                let d1 = diff(j, e, tol.eps);
                let d2 = diff(j, e, tol.eps * 0.5);
                (4.0 * d2 - d1) / 3.0
            })
            .collect();
        let zeros;
        let analytic = match grads.get(&params[j]) {
            Some(g) => g,
            None => {
                zeros = Tensor::zeros(input.shape());
                &zeros
            }
        };
        let scale = numeric.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (e, &n) in numeric.iter().enumerate() {
            let a = analytic.data()[e] as f64;
            let allowed = tol.rtol * n.abs() + tol.atol * scale + floor;
            let ratio = (a - n).abs() / allowed;
            if !ratio.is_finite() || !a.is_finite() || !n.is_finite() {
                return Err(format!(
                    "input {j} element {e}: analytic {a} numeric {n} (not finite)"
                ));
            }
            if ratio > report.worst_ratio {
                report.worst_ratio = ratio;
                report.worst = (j, e, a, n);
            }
        }
        report.checked += input.numel();
    }
    if report.worst_ratio > 1.0 {
        let (j, e, a, n) = report.worst;
        return Err(format!(
            "input {j} element {e}: analytic {a:.6e} vs numeric {n:.6e} ({:.1}x the tolerance)",
            report.worst_ratio
        ));
    }
    Ok(report)
}

/// [`check_gradients`] with the default tolerance, panicking with `name` on failure.
pub fn assert_gradients(name: &str, f: impl Fn(&[Var]) -> Var, inputs: &[&Tensor]) {
    if let Err(e) = check_gradients(f, inputs, Tolerance::default()) {
        panic!("gradcheck {name}: {e}");
    }
}

/// Maps values to `|x| + 0.5`, a safe domain for `log`, `sqrt`, `pow` and divisors.
pub fn positive(t: &Tensor) -> Tensor {
    t.map(|x| x.abs() + 0.5)
}

/// Moves every value at least 0.05 away from each of `kinks` (points where the op is not
/// differentiable), so finite differences with the default step never straddle one.
pub fn away_from(t: &Tensor, kinks: &[f32]) -> Tensor {
    t.map(|mut x| {
        for &k in kinks {
            if (x - k).abs() < 0.05 {
                x = if x >= k { k + 0.05 } else { k - 0.05 };
            }
        }
        x
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `exp` with a backward that is wrong by a factor `1 + bias`, or has its sign flipped
    /// on one element: the kind of bug round-off must not be allowed to hide.
    fn planted_exp(x: &Var, bias: f32, flip_one: bool) -> Var {
        let xv = x.value();
        let y = xv.map(f32::exp);
        let ys = y.clone();
        Var::from_op(y, &[x], move |mut g| {
            for (i, (gi, &yi)) in g.data_mut().iter_mut().zip(ys.data()).enumerate() {
                *gi *= yi * (1.0 + bias);
                if flip_one && i == 3 {
                    *gi = -*gi;
                }
            }
            vec![Some(g)]
        })
    }

    #[test]
    fn correct_backward_passes_with_margin() {
        let x = Tensor::randn(&[4, 6], 1);
        let rep = check_gradients(
            |v| planted_exp(&v[0], 0.0, false),
            &[&x],
            Tolerance::default(),
        )
        .expect("the correct backward must pass");
        assert!(rep.worst_ratio < 0.25, "too little margin: {rep:?}");
        assert_eq!(rep.checked, 24);
    }

    #[test]
    fn planted_wrong_backward_is_caught() {
        let x = Tensor::randn(&[4, 6], 1);
        for bias in [0.01, -0.01] {
            let r = check_gradients(
                |v| planted_exp(&v[0], bias, false),
                &[&x],
                Tolerance::default(),
            );
            assert!(r.is_err(), "a backward off by {bias} passed: {r:?}");
        }
        let r = check_gradients(
            |v| planted_exp(&v[0], 0.0, true),
            &[&x],
            Tolerance::default(),
        );
        let msg = r.expect_err("a sign flip on one element passed");
        assert!(msg.contains("element 3"), "{msg}");
        // A missing gradient (an op that forgets an input) is caught as zeros.
        let y = Tensor::randn(&[4, 6], 2);
        let r = check_gradients(
            |v| v[0].mul(&v[1].detach()),
            &[&x, &y],
            Tolerance::default(),
        );
        assert!(r.is_err(), "a detached input passed");
    }
}
