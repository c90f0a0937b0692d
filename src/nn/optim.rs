//! AdamW with PyTorch's semantics, and global gradient-norm clipping.
//!
//! Both work on plain tensors keyed by parameter name, so they can be tested
//! against PyTorch's numbers without any autograd; the training loop applies
//! them to the values of its autograd parameters.
//!
//! The AdamW update follows `torch.optim.AdamW` (single-tensor CPU path,
//! `amsgrad=False`, `maximize=False`) operation for operation, for each
//! parameter `p` with gradient `g` at its own step count `t` (1-based):
//!
//! ```text
//! p ← p · (1 − lr·λ)                        decoupled weight decay, before the Adam step
//! m ← lerp(m, g, 1 − β1)                     first moment
//! v ← v·β2 + (1 − β2)·g·g                    second moment
//! denom = sqrt(v) / sqrt(1 − β2^t) + ε       ε is added AFTER the bias correction of v
//! p ← p − (lr / (1 − β1^t)) · m / denom
//! ```
//!
//! The scalar factors are computed in `f64` (PyTorch computes them as Python
//! floats) and rounded to `f32` once; the element updates run in `f32` in
//! PyTorch's order, so the result agrees with PyTorch's float32 run to within
//! an ulp or two.

use super::params::NamedTensors;
use crate::tensor::Tensor;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Elements per task of the optimiser's update (small tensors stay on one task).
const CHUNK: usize = 1 << 15;

/// The scalars of one AdamW step of one tensor, rounded to f32 as PyTorch rounds them.
#[derive(Clone, Copy)]
struct UpdateConstants {
    decay: f32,
    decoupled: bool,
    w1: f32,
    w1_rest: f32,
    b2: f32,
    one_minus_b2: f32,
    bc2_sqrt: f32,
    eps: f32,
    neg_step_size: f32,
}

impl UpdateConstants {
    /// The update of parameters `p`, moments `m`, `v` from gradients `grad`, element by
    /// element (in torch's order of operations).
    fn apply(self, p: &mut [f32], m: &mut [f32], v: &mut [f32], grad: &[f32]) {
        let k = self;
        for i in 0..p.len() {
            let g = grad[i];
            if k.decoupled {
                p[i] *= k.decay;
            }
            // torch.lerp picks its formula by the size of the weight.
            m[i] = if k.w1.abs() < 0.5 {
                m[i] + k.w1 * (g - m[i])
            } else {
                g - (g - m[i]) * k.w1_rest
            };
            v[i] = v[i] * k.b2 + k.one_minus_b2 * g * g;
            let denom = v[i].sqrt() / k.bc2_sqrt + k.eps;
            p[i] += k.neg_step_size * m[i] / denom;
        }
    }
}

/// AdamW hyper-parameters (PyTorch's defaults, apart from the learning rate,
/// which is passed to every step so a schedule can drive it).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// β1, the decay of the first moment (PyTorch default 0.9).
    pub beta1: f64,
    /// β2, the decay of the second moment (PyTorch default 0.999).
    pub beta2: f64,
    /// ε, added to the bias-corrected root of the second moment (default 1e-8).
    pub eps: f64,
    /// λ, the decoupled weight decay (PyTorch's AdamW default 0.01).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> AdamWConfig {
        AdamWConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// The per-parameter state of AdamW (PyTorch's `state[p]`): the number of
/// steps this parameter has taken and its two moments, each shaped like the
/// parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct Moments {
    /// Steps taken by this parameter (PyTorch's `state['step']`).
    pub step: u64,
    /// First moment `m` (PyTorch's `exp_avg`).
    pub exp_avg: Tensor,
    /// Second moment `v` (PyTorch's `exp_avg_sq`).
    pub exp_avg_sq: Tensor,
}

/// The AdamW optimiser: hyper-parameters plus the state of every parameter
/// that has received a gradient so far (created lazily, as in PyTorch).
#[derive(Clone, Debug, PartialEq)]
pub struct AdamW {
    /// The hyper-parameters.
    pub config: AdamWConfig,
    state: BTreeMap<String, Moments>,
}

impl AdamW {
    /// A fresh optimiser with no state.
    pub fn new(config: AdamWConfig) -> AdamW {
        AdamW {
            config,
            state: BTreeMap::new(),
        }
    }

    /// One AdamW step of one parameter (`param` and `grad` have the same shape),
    /// with learning rate `lr`. The parameter's state is created on its first step.
    pub fn update(&mut self, name: &str, lr: f64, param: &mut Tensor, grad: &Tensor) {
        assert_eq!(
            param.shape(),
            grad.shape(),
            "AdamW::update: parameter `{name}` has shape {:?} but its gradient {:?}",
            param.shape(),
            grad.shape()
        );
        let c = self.config;
        let st = self
            .state
            .entry(name.to_string())
            .or_insert_with(|| Moments {
                step: 0,
                exp_avg: Tensor::zeros(param.shape()),
                exp_avg_sq: Tensor::zeros(param.shape()),
            });
        assert_eq!(
            st.exp_avg.shape(),
            param.shape(),
            "AdamW::update: state of `{name}` has shape {:?} but the parameter {:?}",
            st.exp_avg.shape(),
            param.shape()
        );
        st.step += 1;
        let t = st.step as f64;
        // Scalars as PyTorch computes them in Python floats, then rounded once.
        let decay = (1.0 - lr * c.weight_decay) as f32;
        let w1 = (1.0 - c.beta1) as f32;
        let w1_rest = (1.0 - w1 as f64) as f32;
        let b2 = c.beta2 as f32;
        let one_minus_b2 = (1.0 - c.beta2) as f32;
        let bias_correction1 = 1.0 - c.beta1.powf(t);
        let bias_correction2 = 1.0 - c.beta2.powf(t);
        let neg_step_size = (-(lr / bias_correction1)) as f32;
        let bc2_sqrt = bias_correction2.sqrt() as f32;
        let eps = c.eps as f32;
        let decoupled = c.weight_decay != 0.0;

        let k = UpdateConstants {
            decay,
            decoupled,
            w1,
            w1_rest,
            b2,
            one_minus_b2,
            bc2_sqrt,
            eps,
            neg_step_size,
        };
        let (p, m, v) = (
            param.data_mut(),
            st.exp_avg.data_mut(),
            st.exp_avg_sq.data_mut(),
        );
        // Every element is updated on its own, so chunks over the pool give the same bits.
        p.par_chunks_mut(CHUNK)
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK))
            .zip(grad.data().par_chunks(CHUNK))
            .for_each(|(((p, m), v), g)| k.apply(p, m, v, g));
    }

    /// One step over every parameter in `params` that has an entry in `grads`
    /// (a parameter without a gradient is skipped and its step count does not
    /// advance, as in PyTorch). Panics if `grads` names a tensor `params` lacks.
    pub fn step_tensors(&mut self, lr: f64, params: &mut NamedTensors, grads: &NamedTensors) {
        for name in grads.names() {
            assert!(
                params.contains(name),
                "AdamW::step_tensors: gradient for unknown parameter `{name}`"
            );
        }
        for (name, p) in params.iter_mut() {
            if let Some(g) = grads.get(name) {
                self.update(name, lr, p, g);
            }
        }
    }

    /// The state of parameter `name`, if it has taken a step.
    pub fn moments(&self, name: &str) -> Option<&Moments> {
        self.state.get(name)
    }

    /// Every parameter's state, ordered by name.
    pub fn all_moments(&self) -> impl Iterator<Item = (&str, &Moments)> {
        self.state.iter().map(|(n, m)| (n.as_str(), m))
    }

    /// Replaces the state of parameter `name` (used when resuming from a checkpoint).
    /// Panics if the two moments have different shapes.
    pub fn set_moments(&mut self, name: &str, moments: Moments) {
        assert_eq!(
            moments.exp_avg.shape(),
            moments.exp_avg_sq.shape(),
            "AdamW::set_moments: moments of `{name}` disagree in shape"
        );
        self.state.insert(name.to_string(), moments);
    }
}

/// Scales all gradients together so that their global L2 norm is at most
/// `max_norm`, with the semantics of `torch.nn.utils.clip_grad_norm_`:
///
/// ```text
/// total = sqrt(Σ_tensors ‖g‖²)
/// coef  = min(1, max_norm / (total + 1e-6))
/// g    ← g · coef            (applied even when coef = 1, as PyTorch does)
/// ```
///
/// Returns `total`, the norm before clipping. The sums are accumulated in
/// `f64`, so the result does not depend on the order of the tensors' chunks.
/// A non-finite norm (an overflowing or NaN gradient) makes every gradient
/// NaN, as in PyTorch with `error_if_nonfinite=False`; callers that want to
/// skip such a step check the returned value.
pub fn clip_grad_norm(grads: &mut [&mut [f32]], max_norm: f32) -> f32 {
    // One task per tensor, each summed in order, then the norms in tensor order: the
    // same sums whatever the thread count.
    let per_tensor: Vec<f64> = grads
        .par_iter()
        .map(|g| {
            g.iter()
                .map(|&x| (x as f64) * (x as f64))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    let total = per_tensor.iter().map(|n| n * n).sum::<f64>().sqrt() as f32;
    let coef = (max_norm / (total + 1e-6)).min(1.0);
    grads
        .par_iter_mut()
        .for_each(|g| g.iter_mut().for_each(|x| *x *= coef));
    total
}

/// [`clip_grad_norm`] over every tensor of a name → gradient map.
pub fn clip_grad_norm_named(grads: &mut NamedTensors, max_norm: f32) -> f32 {
    let mut slices: Vec<&mut [f32]> = grads.iter_mut().map(|(_, t)| t.data_mut()).collect();
    clip_grad_norm(&mut slices, max_norm)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The textbook form of one AdamW step in f64, written independently of the
    /// f32 kernel above, for one scalar parameter.
    fn adamw_f64(p: f64, g: f64, m: f64, v: f64, t: i32, lr: f64, c: AdamWConfig) -> [f64; 3] {
        let p = p * (1.0 - lr * c.weight_decay);
        let m = c.beta1 * m + (1.0 - c.beta1) * g;
        let v = c.beta2 * v + (1.0 - c.beta2) * g * g;
        let m_hat = m / (1.0 - c.beta1.powi(t));
        let v_hat_root = (v / (1.0 - c.beta2.powi(t))).sqrt();
        [p - lr * m_hat / (v_hat_root + c.eps), m, v]
    }

    #[test]
    fn update_and_clipping_give_the_same_bits_on_any_thread_count() {
        // Larger than one task's chunk, so the pool really splits the tensor.
        let n = 3 * CHUNK + 77;
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut opt = AdamW::new(AdamWConfig {
                    weight_decay: 0.01,
                    ..AdamWConfig::default()
                });
                let mut p = Tensor::randn(&[n], 1);
                let mut g1 = Tensor::randn(&[n], 2);
                let mut g2 = Tensor::randn(&[7], 3);
                let norm = clip_grad_norm(&mut [g1.data_mut(), g2.data_mut()], 0.5);
                for _ in 0..3 {
                    opt.update("w", 1e-3, &mut p, &g1);
                }
                let bits = |t: &Tensor| t.data().iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                (norm.to_bits(), bits(&p), bits(&g1), bits(&g2))
            })
        };
        let one = run(1);
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
    }

    #[test]
    fn matches_the_textbook_update_over_many_steps() {
        let c = AdamWConfig {
            weight_decay: 0.1,
            ..AdamWConfig::default()
        };
        let mut opt = AdamW::new(c);
        let mut p = Tensor::from_slice(&[0.5, -1.5, 2.0], &[3]);
        let mut reference: Vec<[f64; 3]> = p.data().iter().map(|&x| [x as f64, 0.0, 0.0]).collect();
        for step in 1..=50 {
            let grad = Tensor::from_vec(
                p.data()
                    .iter()
                    .enumerate()
                    .map(|(i, &x)| 2.0 * x - i as f32 + (step as f32 * 0.3).sin())
                    .collect(),
                &[3],
            );
            for (i, r) in reference.iter_mut().enumerate() {
                let g = grad.data()[i] as f64;
                *r = adamw_f64(r[0], g, r[1], r[2], step, 1e-2, c);
            }
            opt.update("w", 1e-2, &mut p, &grad);
        }
        for (i, r) in reference.iter().enumerate() {
            assert!((p.data()[i] as f64 - r[0]).abs() < 1e-5, "{i}: {p:?} {r:?}");
        }
        assert_eq!(opt.moments("w").map(|m| m.step), Some(50));
    }

    #[test]
    fn epsilon_is_added_after_the_bias_correction() {
        // With g = 1e-7 on the first step, sqrt(v_hat) = 1e-7 exactly, so the
        // step is lr·1e-7/(1e-7+1e-8) = lr/1.1. Adding ε before dividing by
        // sqrt(1-β2) would give lr·1e-7/(1e-7 + 1e-8/sqrt(0.001)) ≈ lr/4.2 instead.
        let c = AdamWConfig {
            weight_decay: 0.0,
            ..AdamWConfig::default()
        };
        let mut opt = AdamW::new(c);
        let mut p = Tensor::from_slice(&[0.0], &[1]);
        opt.update("w", 1.0, &mut p, &Tensor::from_slice(&[1e-7], &[1]));
        assert!((p.data()[0] + 1.0 / 1.1).abs() < 1e-4, "{:?}", p);
    }

    #[test]
    fn weight_decay_is_decoupled_from_the_gradient() {
        // A zero gradient leaves the Adam part at exactly zero, so only the
        // decay acts: p ← p·(1 − lr·λ). (L2-regularised Adam would instead feed
        // λ·p through the moments and move p by about lr.)
        let c = AdamWConfig {
            weight_decay: 0.5,
            ..AdamWConfig::default()
        };
        let mut opt = AdamW::new(c);
        let mut p = Tensor::from_slice(&[2.0], &[1]);
        opt.update("w", 0.1, &mut p, &Tensor::zeros(&[1]));
        assert_eq!(p.data()[0], 2.0 * 0.95);
    }

    #[test]
    fn parameters_without_gradients_keep_their_step_count() {
        let mut opt = AdamW::new(AdamWConfig::default());
        let mut params = NamedTensors::new();
        params.insert("a", Tensor::ones(&[2]));
        params.insert("b", Tensor::ones(&[2]));
        let mut grads = NamedTensors::new();
        grads.insert("a", Tensor::ones(&[2]));
        opt.step_tensors(1e-3, &mut params, &grads);
        opt.step_tensors(1e-3, &mut params, &grads);
        assert_eq!(opt.moments("a").map(|m| m.step), Some(2));
        assert!(opt.moments("b").is_none());
        assert_eq!(params.get("b"), Some(&Tensor::ones(&[2])));
    }

    #[test]
    fn clipping_scales_by_the_global_norm_with_the_small_offset() {
        let mut a = vec![3.0f32, 0.0];
        let mut b = vec![0.0f32, 4.0, 0.0];
        let total = clip_grad_norm(&mut [&mut a, &mut b], 1.0);
        assert_eq!(total, 5.0);
        let coef = 1.0 / (5.0 + 1e-6f32);
        assert_eq!(a, vec![3.0 * coef, 0.0]);
        assert_eq!(b, vec![0.0, 4.0 * coef, 0.0]);
        // Below the threshold the coefficient clamps to one: nothing changes.
        let mut c = vec![0.3f32, 0.4];
        assert!((clip_grad_norm(&mut [&mut c], 1.0) - 0.5).abs() < 1e-7);
        assert_eq!(c, vec![0.3, 0.4]);
    }
}
