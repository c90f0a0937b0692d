//! `Linear`: `y = x · Wᵀ + b`, with PyTorch's layout, names and default init.

use super::init;
use super::module::{Module, ParamVisitor};
use crate::autograd::Var;
use crate::tensor::{SeededRng, Tensor};

/// A fully connected layer.
///
/// Layout: `weight` is `[out, in]` (PyTorch's `nn.Linear.weight`), `bias` is
/// `[out]`; the input is `[.., in]` with at least two axes (`[B, in]`,
/// `[B, T, in]`, ...) and the output `[.., out]`.
pub struct Linear {
    /// `[out, in]`.
    pub weight: Var,
    /// `[out]`, when the layer has one.
    pub bias: Option<Var>,
}

impl Linear {
    /// PyTorch's default init: weight `kaiming_uniform_(a=√5)`, which is
    /// `U(−1/√in, 1/√in)`, and bias `U(−1/√in, 1/√in)` (fan_in = `in`).
    pub fn new(in_features: usize, out_features: usize, bias: bool, rng: &mut SeededRng) -> Linear {
        let weight = init::kaiming_uniform_a_sqrt5(out_features, in_features, rng);
        let bound = 1.0 / (in_features as f32).sqrt();
        let bias = bias.then(|| Var::param(init::uniform(&[out_features], bound, rng)));
        Linear {
            weight: Var::param(weight),
            bias,
        }
    }

    /// A layer with all weights and biases zero (DiT's adaLN modulation, which
    /// starts every residual block as the identity).
    pub fn zeros(in_features: usize, out_features: usize, bias: bool) -> Linear {
        Linear {
            weight: Var::param(Tensor::zeros(&[out_features, in_features])),
            bias: bias.then(|| Var::param(Tensor::zeros(&[out_features]))),
        }
    }

    /// A layer from given values. Panics unless `weight` is `[out, in]` and
    /// `bias` (if any) is `[out]`.
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>) -> Linear {
        assert_eq!(
            weight.rank(),
            2,
            "Linear: weight {:?} is not [out, in]",
            weight.shape()
        );
        if let Some(b) = &bias {
            assert_eq!(
                b.shape(),
                &weight.shape()[..1],
                "Linear: bias {:?} does not match weight {:?}",
                b.shape(),
                weight.shape()
            );
        }
        Linear {
            weight: Var::param(weight),
            bias: bias.map(Var::param),
        }
    }

    /// Input width.
    pub fn in_features(&self) -> usize {
        self.weight.shape()[1]
    }

    /// Output width.
    pub fn out_features(&self) -> usize {
        self.weight.shape()[0]
    }

    /// `x · Wᵀ + b` over the last axis: `[.., in] → [.., out]` (one fused op).
    pub fn forward(&self, x: &Var) -> Var {
        assert!(
            x.shape().len() >= 2 && x.shape().last() == Some(&self.in_features()),
            "Linear: input {:?} does not end in {} features (weight {:?})",
            x.shape(),
            self.in_features(),
            self.weight.shape()
        );
        x.linear(&self.weight, self.bias.as_ref())
    }
}

impl Module for Linear {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.param("weight", &self.weight);
        if let Some(b) = &self.bias {
            v.param("bias", b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::nn::module::named_params;

    #[test]
    fn forward_is_x_times_w_transposed_plus_b() {
        // W = [[1, 2], [3, 4], [5, 6]] (out 3, in 2), b = [1, 0, -1].
        let w = Tensor::from_slice(&[1., 2., 3., 4., 5., 6.], &[3, 2]);
        let l = Linear::from_tensors(w, Some(Tensor::from_slice(&[1., 0., -1.], &[3])));
        let x = Var::constant(Tensor::from_slice(&[1., 1., 0., 2.], &[2, 2]));
        let y = l.forward(&x);
        assert_eq!(y.shape(), &[2, 3]);
        assert_eq!(y.value().data(), &[4., 7., 10., 5., 8., 11.]);
    }

    #[test]
    fn gradients_of_input_weight_and_bias() {
        let x = Tensor::randn(&[2, 3, 4], 1);
        let w = Tensor::randn(&[5, 4], 2);
        let b = Tensor::randn(&[5], 3);
        assert_gradients(
            "linear",
            |v| {
                let l = Linear {
                    weight: v[1].clone(),
                    bias: Some(v[2].clone()),
                };
                l.forward(&v[0])
            },
            &[&x, &w, &b],
        );
    }

    #[test]
    fn names_shapes_and_default_init() {
        let mut rng = SeededRng::new(0);
        let l = Linear::new(16, 8, true, &mut rng);
        let p = named_params(&l, "proj");
        assert_eq!(p[0].0, "proj.weight");
        assert_eq!(p[0].1.shape(), &[8, 16]);
        assert_eq!(p[1].0, "proj.bias");
        let bound = 0.25;
        for (_, v) in &p {
            assert!(v.value().data().iter().all(|x| x.abs() <= bound));
        }
        assert_eq!(named_params(&Linear::zeros(2, 2, false), "").len(), 1);
    }
}
