//! `TransformerEncoderLayer` with PyTorch's names (`self_attn`, `linear1`,
//! `linear2`, `norm1`, `norm2`) and both residual orders.
//!
//! Layout: `x` `[B, T, C]`, key-padding mask `[B, T]` (`true` = padding).
//!
//! ```text
//! post-norm (PyTorch default, DART):  x = norm1(x + drop(SA(x)))
//!                                     x = norm2(x + drop(FF(x)))
//! pre-norm (norm_first):              x = x + drop(SA(norm1(x)))
//!                                     x = x + drop(FF(norm2(x)))
//! FF(x) = linear2(drop(act(linear1(x))))
//! ```

use super::attention::MultiheadAttention;
use super::dropout::Dropout;
use super::linear::Linear;
use super::module::{Ctx, Module, ParamVisitor};
use super::norm::LayerNorm;
use crate::autograd::Var;
use crate::tensor::SeededRng;

/// The feed-forward non-linearity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Activation {
    /// `max(0, x)` (PyTorch's default).
    Relu,
    /// The exact GELU, `x·Φ(x)` (`F.gelu`, approximate='none').
    Gelu,
}

impl Activation {
    /// Applies the non-linearity.
    pub fn apply(self, x: &Var) -> Var {
        match self {
            Activation::Relu => x.relu(),
            Activation::Gelu => x.gelu(),
        }
    }
}

/// The sizes and options of an encoder layer.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EncoderLayerConfig {
    /// Width C (`d_model`).
    pub d_model: usize,
    /// Attention heads.
    pub heads: usize,
    /// Hidden width of the feed-forward block (`dim_feedforward`).
    pub ff: usize,
    /// Dropout probability (attention weights, residual branches, feed-forward).
    pub dropout: f32,
    /// The feed-forward non-linearity.
    pub activation: Activation,
    /// Pre-norm (`norm_first=True`) instead of post-norm.
    pub norm_first: bool,
    /// Layer-norm epsilon (PyTorch default 1e-5).
    pub eps: f32,
}

/// One transformer encoder layer.
pub struct TransformerEncoderLayer {
    /// Self-attention.
    pub self_attn: MultiheadAttention,
    /// `Linear(C → ff)`.
    pub linear1: Linear,
    /// `Linear(ff → C)`.
    pub linear2: Linear,
    /// Norm of the attention branch.
    pub norm1: LayerNorm,
    /// Norm of the feed-forward branch.
    pub norm2: LayerNorm,
    /// Dropout on the residual branches and inside the feed-forward block.
    pub dropout: Dropout,
    /// The feed-forward non-linearity.
    pub activation: Activation,
    /// Pre-norm instead of post-norm.
    pub norm_first: bool,
}

impl TransformerEncoderLayer {
    /// A layer with PyTorch's default initialisation.
    pub fn new(cfg: EncoderLayerConfig, rng: &mut SeededRng) -> TransformerEncoderLayer {
        TransformerEncoderLayer {
            self_attn: MultiheadAttention::new(cfg.d_model, cfg.heads, cfg.dropout, rng),
            linear1: Linear::new(cfg.d_model, cfg.ff, true, rng),
            linear2: Linear::new(cfg.ff, cfg.d_model, true, rng),
            norm1: LayerNorm::new(cfg.d_model, cfg.eps, true),
            norm2: LayerNorm::new(cfg.d_model, cfg.eps, true),
            dropout: Dropout::new(cfg.dropout),
            activation: cfg.activation,
            norm_first: cfg.norm_first,
        }
    }

    fn feed_forward(&self, ctx: &Ctx, x: &Var) -> Var {
        let h = self.activation.apply(&self.linear1.forward(x));
        self.linear2.forward(&self.dropout.forward(ctx, &h))
    }

    /// Runs the layer on `x` `[B, T, C]`.
    pub fn forward(&self, ctx: &Ctx, x: &Var, key_padding: Option<&[bool]>) -> Var {
        let d = &self.dropout;
        if self.norm_first {
            let sa = self
                .self_attn
                .forward_self(ctx, &self.norm1.forward(x), key_padding);
            let x = x.add(&d.forward(ctx, &sa));
            let ff = self.feed_forward(ctx, &self.norm2.forward(&x));
            x.add(&d.forward(ctx, &ff))
        } else {
            let sa = self.self_attn.forward_self(ctx, x, key_padding);
            let x = self.norm1.forward(&x.add(&d.forward(ctx, &sa)));
            let ff = self.feed_forward(ctx, &x);
            self.norm2.forward(&x.add(&d.forward(ctx, &ff)))
        }
    }

    /// Rows `start..start + len` of [`TransformerEncoderLayer::forward`] on `x`
    /// `[B, T, C]`, giving `[B, len, C]`, for a caller that reads only those tokens (the
    /// last layer of a stack whose output is read at a few positions). The attention's
    /// keys and values come from every token; its queries, the residuals, the norms and
    /// the feed-forward run on the kept rows alone. Each of those is computed row by row
    /// by the same kernels, so without dropout the result has the bits of the full
    /// layer's rows (`forward_rows_gives_the_rows_of_forward`); in training the dropout
    /// masks are drawn over the kept rows only.
    pub fn forward_rows(
        &self,
        ctx: &Ctx,
        x: &Var,
        key_padding: Option<&[bool]>,
        start: usize,
        len: usize,
    ) -> Var {
        let d = &self.dropout;
        let rows = x.narrow(1, start, len);
        if self.norm_first {
            let n = self.norm1.forward(x);
            let sa = self
                .self_attn
                .forward_cross(ctx, &n.narrow(1, start, len), &n, key_padding);
            let x = rows.add(&d.forward(ctx, &sa));
            let ff = self.feed_forward(ctx, &self.norm2.forward(&x));
            x.add(&d.forward(ctx, &ff))
        } else {
            let sa = self.self_attn.forward_cross(ctx, &rows, x, key_padding);
            let x = self.norm1.forward(&rows.add(&d.forward(ctx, &sa)));
            let ff = self.feed_forward(ctx, &x);
            self.norm2.forward(&x.add(&d.forward(ctx, &ff)))
        }
    }

    /// Every `[out, in]` weight of the layer (the ones DART re-initialises
    /// Xavier-uniform: parameters with more than one axis).
    pub fn matrices(&self) -> [&Var; 4] {
        [
            &self.self_attn.in_proj_weight,
            &self.self_attn.out_proj.weight,
            &self.linear1.weight,
            &self.linear2.weight,
        ]
    }
}

impl Module for TransformerEncoderLayer {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.child("self_attn", &self.self_attn);
        v.child("linear1", &self.linear1);
        v.child("linear2", &self.linear2);
        v.child("norm1", &self.norm1);
        v.child("norm2", &self.norm2);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::nn::module::{count_params, named_params};
    use crate::tensor::Tensor;

    fn cfg(norm_first: bool, activation: Activation) -> EncoderLayerConfig {
        EncoderLayerConfig {
            d_model: 4,
            heads: 2,
            ff: 6,
            dropout: 0.1,
            activation,
            norm_first,
            eps: 1e-5,
        }
    }

    #[test]
    fn names_and_count_match_pytorch() {
        let l = TransformerEncoderLayer::new(cfg(false, Activation::Gelu), &mut SeededRng::new(1));
        let names: Vec<String> = named_params(&l, "").into_iter().map(|p| p.0).collect();
        assert_eq!(
            names,
            [
                "self_attn.in_proj_weight",
                "self_attn.in_proj_bias",
                "self_attn.out_proj.weight",
                "self_attn.out_proj.bias",
                "linear1.weight",
                "linear1.bias",
                "linear2.weight",
                "linear2.bias",
                "norm1.weight",
                "norm1.bias",
                "norm2.weight",
                "norm2.bias"
            ]
        );
        // 3·4·4+12 + 16+4 + 6·4+6 + 4·6+4 + 4·2·2
        assert_eq!(count_params(&l), 60 + 20 + 30 + 28 + 16);
    }

    #[test]
    fn both_norm_orders_have_correct_gradients_and_masked_keys_are_ignored() {
        let x = Tensor::randn(&[2, 3, 4], 2);
        let mask = [false, false, true, false, false, false];
        for norm_first in [false, true] {
            for act in [Activation::Gelu, Activation::Relu] {
                let layer =
                    TransformerEncoderLayer::new(cfg(norm_first, act), &mut SeededRng::new(3));
                assert_gradients(
                    "encoder layer input",
                    |v| layer.forward(&Ctx::eval(), &v[0], Some(&mask)),
                    &[&x],
                );
                let mut x2 = x.clone();
                x2.data_mut()[8] += 5.0; // token 2 of batch 0, a padded key
                let y1 = layer
                    .forward(&Ctx::eval(), &Var::constant(x.clone()), Some(&mask))
                    .value();
                let y2 = layer
                    .forward(&Ctx::eval(), &Var::constant(x2), Some(&mask))
                    .value();
                // Rows 0 and 1 of batch 0 and all of batch 1 see no change.
                assert_eq!(&y1.data()[..8], &y2.data()[..8]);
                assert_eq!(&y1.data()[12..], &y2.data()[12..]);
            }
        }
    }

    #[test]
    fn training_mode_applies_dropout_reproducibly() {
        let layer =
            TransformerEncoderLayer::new(cfg(false, Activation::Gelu), &mut SeededRng::new(4));
        let x = Var::constant(Tensor::randn(&[2, 3, 4], 5));
        let e = layer.forward(&Ctx::eval(), &x, None).value();
        let t1 = layer.forward(&Ctx::train(9), &x, None).value();
        let t2 = layer.forward(&Ctx::train(9), &x, None).value();
        assert_eq!(*t1, *t2);
        assert_ne!(*t1, *e);
    }

    #[test]
    fn forward_rows_gives_the_rows_of_forward() {
        let mask = [
            false, false, true, false, false, false, false, true, false, false,
        ];
        for norm_first in [false, true] {
            let mut c = cfg(norm_first, Activation::Gelu);
            c.d_model = 8;
            c.ff = 16;
            let layer = TransformerEncoderLayer::new(c, &mut SeededRng::new(5));
            let x = Var::constant(Tensor::randn(&[2, 5, 8], 6));
            let full = layer.forward(&Ctx::eval(), &x, Some(&mask)).value();
            let part = layer
                .forward_rows(&Ctx::eval(), &x, Some(&mask), 1, 3)
                .value();
            assert_eq!(part.shape(), &[2, 3, 8]);
            for b in 0..2 {
                let want = &full.data()[(b * 5 + 1) * 8..(b * 5 + 4) * 8];
                assert_eq!(
                    want,
                    &part.data()[b * 24..(b + 1) * 24],
                    "norm_first {norm_first}"
                );
            }
        }
    }
}
