//! `LayerNorm` (with or without affine parameters) and DiT's adaptive layer norm.
//!
//! Shapes: B batch, T tokens, C channels, D the width of the conditioning vector.

use super::linear::Linear;
use super::module::{Module, ParamVisitor};
use crate::autograd::Var;
use crate::tensor::Tensor;

/// `nn.LayerNorm(C, eps, elementwise_affine)` over the last axis:
/// `y = (x − mean) / √(var + eps) · weight + bias`, biased variance.
pub struct LayerNorm {
    /// `[C]`, initialised to ones; `None` without affine parameters.
    pub weight: Option<Var>,
    /// `[C]`, initialised to zeros; `None` without affine parameters.
    pub bias: Option<Var>,
    /// Added to the variance (PyTorch's default 1e-5; BERT-style encoders use 1e-12).
    pub eps: f32,
    dim: usize,
}

impl LayerNorm {
    /// A layer norm of width `dim`; `affine` adds the weight and bias.
    pub fn new(dim: usize, eps: f32, affine: bool) -> LayerNorm {
        LayerNorm {
            weight: affine.then(|| Var::param(Tensor::ones(&[dim]))),
            bias: affine.then(|| Var::param(Tensor::zeros(&[dim]))),
            eps,
            dim,
        }
    }

    /// A layer norm from given affine values (each `[C]` or absent).
    pub fn from_tensors(weight: Option<Tensor>, bias: Option<Tensor>, eps: f32) -> LayerNorm {
        let dim = weight
            .as_ref()
            .or(bias.as_ref())
            .map(|t| t.numel())
            .expect("LayerNorm::from_tensors: give at least one of weight and bias");
        for t in weight.iter().chain(bias.iter()) {
            assert_eq!(
                t.shape(),
                &[dim],
                "LayerNorm: affine shapes {:?} disagree",
                t.shape()
            );
        }
        LayerNorm {
            weight: weight.map(Var::param),
            bias: bias.map(Var::param),
            eps,
            dim,
        }
    }

    /// Normalises `[.., C]` over its last axis.
    pub fn forward(&self, x: &Var) -> Var {
        assert_eq!(
            x.shape().last(),
            Some(&self.dim),
            "LayerNorm: input {:?} does not end in {} channels",
            x.shape(),
            self.dim
        );
        x.layer_norm(self.weight.as_ref(), self.bias.as_ref(), self.eps)
    }
}

impl Module for LayerNorm {
    fn visit_params(&self, v: &mut ParamVisitor) {
        if let Some(w) = &self.weight {
            v.param("weight", w);
        }
        if let Some(b) = &self.bias {
            v.param("bias", b);
        }
    }
}

/// DiT's adaptive layer norm ("adaLN-Zero"): a layer norm without affine
/// parameters whose scale and shift come from the conditioning vector,
///
/// ```text
/// (shift, scale, gate) = chunk₃(Linear(SiLU(cond)))     Linear zero-initialised
/// y = LN(x) · (1 + scale) + shift
/// ```
///
/// and a `gate` the caller multiplies the residual branch by (`x + gate · f(y)`).
/// The zero init makes every block start as the identity. The chunk order is
/// DiT's (shift, scale, gate). The modulation is named
/// `adaLN_modulation.1` as DiT's `nn.Sequential(nn.SiLU(), nn.Linear(..))`.
///
/// Layout: `x` `[B, T, C]`, `cond` `[B, D]`; `y` `[B, T, C]`, `gate` `[B, 1, C]`.
pub struct AdaLayerNorm {
    /// `Linear(D → 3C)`, zero-initialised.
    pub modulation: Linear,
    /// The affine-free layer norm (DiT uses eps 1e-6).
    pub norm: LayerNorm,
}

impl AdaLayerNorm {
    /// Modulates width `dim` from a conditioning vector of width `cond_dim`.
    pub fn new(dim: usize, cond_dim: usize, eps: f32) -> AdaLayerNorm {
        AdaLayerNorm {
            modulation: Linear::zeros(cond_dim, 3 * dim, true),
            norm: LayerNorm::new(dim, eps, false),
        }
    }

    /// `(LN(x)·(1 + scale) + shift, gate)`.
    pub fn forward(&self, x: &Var, cond: &Var) -> (Var, Var) {
        let b = x.shape()[0];
        assert!(
            x.shape().len() == 3 && cond.shape().len() == 2 && cond.shape()[0] == b,
            "AdaLayerNorm: x {:?} and cond {:?} are not [B, T, C] and [B, D]",
            x.shape(),
            cond.shape()
        );
        self.apply(x, &self.modulate(cond))
    }

    /// The modulation `Linear(SiLU(cond))` `[B, 3C]` (shift | scale | gate), which
    /// depends on the condition only: a caller can compute it for many conditions in
    /// one batch and hand each slice to [`AdaLayerNorm::apply`].
    pub fn modulate(&self, cond: &Var) -> Var {
        self.modulation.forward(&cond.silu())
    }

    /// `(LN(x)·(1 + scale) + shift, gate)` for `x` `[B, T, C]` and a modulation
    /// `m` `[B, 3C]` from [`AdaLayerNorm::modulate`].
    pub fn apply(&self, x: &Var, m: &Var) -> (Var, Var) {
        let (b, c) = (x.shape()[0], self.modulation.out_features() / 3);
        assert!(
            x.shape().len() == 3 && m.shape() == [b, 3 * c],
            "AdaLayerNorm: x {:?} and modulation {:?} are not [B, T, C] and [B, 3C]",
            x.shape(),
            m.shape()
        );
        let m = m.reshape(&[b, 1, 3 * c]);
        let shift = m.narrow(2, 0, c);
        let scale = m.narrow(2, c, c);
        let gate = m.narrow(2, 2 * c, c);
        let y = self.norm.forward(x).mul(&scale.add_scalar(1.0)).add(&shift);
        (y, gate)
    }
}

impl Module for AdaLayerNorm {
    fn visit_params(&self, v: &mut ParamVisitor) {
        // DiT's Sequential(SiLU, Linear): the Linear is element 1.
        v.child("adaLN_modulation.1", &self.modulation);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::nn::module::named_params;
    use crate::tensor::SeededRng;

    #[test]
    fn layer_norm_normalises_rows_and_has_pytorch_names() {
        let ln = LayerNorm::new(4, 1e-5, true);
        let y = ln.forward(&Var::constant(Tensor::from_slice(
            &[1., 2., 3., 4.],
            &[1, 4],
        )));
        let v = y.value();
        let mean: f32 = v.data().iter().sum::<f32>() / 4.0;
        let var: f32 = v
            .data()
            .iter()
            .map(|x| (x - mean) * (x - mean))
            .sum::<f32>()
            / 4.0;
        assert!(
            mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-4,
            "{mean} {var}"
        );
        let names: Vec<String> = named_params(&ln, "norm1")
            .into_iter()
            .map(|p| p.0)
            .collect();
        assert_eq!(names, ["norm1.weight", "norm1.bias"]);
        assert!(named_params(&LayerNorm::new(4, 1e-6, false), "").is_empty());
    }

    #[test]
    fn ada_ln_starts_as_plain_layer_norm_with_zero_gate() {
        let a = AdaLayerNorm::new(4, 3, 1e-6);
        let x = Var::constant(Tensor::randn(&[2, 5, 4], 1));
        let cond = Var::constant(Tensor::randn(&[2, 3], 2));
        let (y, gate) = a.forward(&x, &cond);
        let plain = x.layer_norm(None, None, 1e-6);
        assert_eq!(*y.value(), *plain.value());
        assert_eq!(gate.shape(), &[2, 1, 4]);
        assert!(gate.value().data().iter().all(|&g| g == 0.0));
        let names: Vec<String> = named_params(&a, "blocks.0")
            .into_iter()
            .map(|p| p.0)
            .collect();
        assert_eq!(
            names,
            [
                "blocks.0.adaLN_modulation.1.weight",
                "blocks.0.adaLN_modulation.1.bias"
            ]
        );
    }

    #[test]
    fn ada_ln_gradients_and_modulation_formula() {
        let mut rng = SeededRng::new(4);
        let lin = Linear::new(3, 12, true, &mut rng);
        let (w, b) = (lin.weight.value(), lin.bias.as_ref().expect("bias").value());
        let x = Tensor::randn(&[2, 3, 4], 5);
        let cond = Tensor::randn(&[2, 3], 6);
        let f = |v: &[Var]| {
            let a = AdaLayerNorm {
                modulation: Linear {
                    weight: v[2].clone(),
                    bias: Some(v[3].clone()),
                },
                norm: LayerNorm::new(4, 1e-6, false),
            };
            let (y, gate) = a.forward(&v[0], &v[1]);
            y.add(&gate)
        };
        assert_gradients("adaln", f, &[&x, &cond, &w, &b]);
        // y[b, t, :] = LN(x)·(1 + scale_b) + shift_b with m = W·silu(cond) + bias.
        let out = f(&[
            Var::constant(x.clone()),
            Var::constant(cond.clone()),
            Var::constant((*w).clone()),
            Var::constant((*b).clone()),
        ]);
        let silu = |z: f32| z / (1.0 + (-z).exp());
        let m: Vec<f32> = (0..12)
            .map(|j| {
                b.data()[j]
                    + (0..3)
                        .map(|i| w.data()[j * 3 + i] * silu(cond.data()[i]))
                        .sum::<f32>()
            })
            .collect();
        let row = &x.data()[..4];
        let mu = row.iter().sum::<f32>() / 4.0;
        let var = row.iter().map(|v| (v - mu) * (v - mu)).sum::<f32>() / 4.0;
        let want = (row[1] - mu) / (var + 1e-6).sqrt() * (1.0 + m[4 + 1]) + m[1] + m[8 + 1];
        assert!((out.value().data()[1] - want).abs() < 1e-5);
    }
}
