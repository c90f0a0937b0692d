//! The skip ("U-Net") transformer stack of DART's motion VAE (METHOD-NOTES
//! §1.2, MLD's `SkipTransformerEncoder`).
//!
//! With L layers (L odd): (L−1)/2 input blocks, one middle block, (L−1)/2
//! output blocks. The output of every input block is pushed on a stack; before
//! each output block the current activation is concatenated along channels
//! with the most recent stack entry and projected back to C by its own
//! `Linear(2C → C)`. A final LayerNorm(C) follows.
//!
//! ```text
//! x → in_0 → in_1 → … → in_{n−1} → mid → [·, in_{n−1}] → lin_0 → out_0 → … → [·, in_0] → lin_{n−1} → out_{n−1} → norm
//! ```
//!
//! Layout: `x` `[B, T, C]`, key-padding mask `[B, T]` (`true` = padding).
//! Names follow MLD: `input_blocks.i`, `middle_block`, `output_blocks.i`,
//! `linear_blocks.i`, `norm`. Every parameter with more than one axis is
//! re-drawn Xavier-uniform after construction, as MLD's `_reset_parameters` does.

use super::init;
use super::linear::Linear;
use super::module::{Ctx, Module, ParamVisitor};
use super::norm::LayerNorm;
use super::transformer::{EncoderLayerConfig, TransformerEncoderLayer};
use crate::autograd::{concat, Var};
use crate::tensor::SeededRng;

/// The skip-connected transformer stack.
pub struct SkipTransformer {
    /// The final norm.
    pub norm: LayerNorm,
    /// The (L−1)/2 blocks before the middle.
    pub input_blocks: Vec<TransformerEncoderLayer>,
    /// The middle block.
    pub middle_block: TransformerEncoderLayer,
    /// The (L−1)/2 blocks after the middle.
    pub output_blocks: Vec<TransformerEncoderLayer>,
    /// One `Linear(2C → C)` in front of each output block.
    pub linear_blocks: Vec<Linear>,
}

impl SkipTransformer {
    /// `num_layers` encoder layers of `layer` shape. Panics unless `num_layers` is odd.
    pub fn new(
        layer: EncoderLayerConfig,
        num_layers: usize,
        rng: &mut SeededRng,
    ) -> SkipTransformer {
        assert!(
            num_layers % 2 == 1,
            "SkipTransformer: {num_layers} layers is not an odd number"
        );
        let n = (num_layers - 1) / 2;
        let c = layer.d_model;
        let input_blocks: Vec<_> = (0..n)
            .map(|_| TransformerEncoderLayer::new(layer, rng))
            .collect();
        let middle_block = TransformerEncoderLayer::new(layer, rng);
        let output_blocks: Vec<_> = (0..n)
            .map(|_| TransformerEncoderLayer::new(layer, rng))
            .collect();
        let linear_blocks: Vec<_> = (0..n).map(|_| Linear::new(2 * c, c, true, rng)).collect();
        let s = SkipTransformer {
            norm: LayerNorm::new(c, layer.eps, true),
            input_blocks,
            middle_block,
            output_blocks,
            linear_blocks,
        };
        // MLD re-draws every matrix Xavier-uniform; vectors keep their init.
        let mut matrices: Vec<&Var> = Vec::new();
        for l in s
            .input_blocks
            .iter()
            .chain([&s.middle_block])
            .chain(&s.output_blocks)
        {
            matrices.extend(l.matrices());
        }
        matrices.extend(s.linear_blocks.iter().map(|l| &l.weight));
        for w in matrices {
            let (out, inp) = (w.shape()[0], w.shape()[1]);
            w.set_value(init::xavier_uniform(out, inp, rng));
        }
        s
    }

    /// Runs the stack on `x` `[B, T, C]`.
    pub fn forward(&self, ctx: &Ctx, x: &Var, key_padding: Option<&[bool]>) -> Var {
        let mut x = x.clone();
        let mut skips = Vec::with_capacity(self.input_blocks.len());
        for block in &self.input_blocks {
            x = block.forward(ctx, &x, key_padding);
            skips.push(x.clone());
        }
        x = self.middle_block.forward(ctx, &x, key_padding);
        for (block, linear) in self.output_blocks.iter().zip(&self.linear_blocks) {
            let skip = skips.pop().expect("one skip per output block");
            x = linear.forward(&concat(&[&x, &skip], 2));
            x = block.forward(ctx, &x, key_padding);
        }
        self.norm.forward(&x)
    }

    /// Rows `start..start + len` of [`SkipTransformer::forward`] (`[B, len, C]`), for a
    /// caller that reads only those tokens: the last layer runs
    /// [`TransformerEncoderLayer::forward_rows`] (every earlier layer's output is
    /// attended to by the next, so all tokens go through them), and the final norm
    /// runs on the kept rows. The same bits as the full stack's rows without dropout.
    pub fn forward_rows(
        &self,
        ctx: &Ctx,
        x: &Var,
        key_padding: Option<&[bool]>,
        start: usize,
        len: usize,
    ) -> Var {
        let n = self.output_blocks.len();
        let mut x = x.clone();
        let mut skips = Vec::with_capacity(self.input_blocks.len());
        for block in &self.input_blocks {
            x = block.forward(ctx, &x, key_padding);
            skips.push(x.clone());
        }
        if n == 0 {
            let y = self
                .middle_block
                .forward_rows(ctx, &x, key_padding, start, len);
            return self.norm.forward(&y);
        }
        x = self.middle_block.forward(ctx, &x, key_padding);
        for (i, (block, linear)) in self
            .output_blocks
            .iter()
            .zip(&self.linear_blocks)
            .enumerate()
        {
            let skip = skips.pop().expect("one skip per output block");
            x = linear.forward(&concat(&[&x, &skip], 2));
            x = if i + 1 == n {
                block.forward_rows(ctx, &x, key_padding, start, len)
            } else {
                block.forward(ctx, &x, key_padding)
            };
        }
        self.norm.forward(&x)
    }
}

impl Module for SkipTransformer {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.child("norm", &self.norm);
        v.list("input_blocks", &self.input_blocks);
        v.child("middle_block", &self.middle_block);
        v.list("output_blocks", &self.output_blocks);
        v.list("linear_blocks", &self.linear_blocks);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::nn::module::named_params;
    use crate::nn::transformer::Activation;
    use crate::tensor::Tensor;

    fn layer() -> EncoderLayerConfig {
        EncoderLayerConfig {
            d_model: 4,
            heads: 2,
            ff: 8,
            dropout: 0.1,
            activation: Activation::Gelu,
            norm_first: false,
            eps: 1e-5,
        }
    }

    #[test]
    fn names_follow_mld_and_matrices_are_xavier() {
        let s = SkipTransformer::new(layer(), 5, &mut SeededRng::new(1));
        let names: Vec<String> = named_params(&s, "vae.encoder")
            .into_iter()
            .map(|p| p.0)
            .collect();
        for want in [
            "vae.encoder.norm.weight",
            "vae.encoder.input_blocks.1.self_attn.in_proj_weight",
            "vae.encoder.middle_block.linear2.bias",
            "vae.encoder.output_blocks.0.norm2.weight",
            "vae.encoder.linear_blocks.1.weight",
        ] {
            assert!(
                names.iter().any(|n| n == want),
                "{want} missing from {names:?}"
            );
        }
        assert_eq!(names.len(), 2 + 5 * 12 + 2 * 2);
        // linear_blocks weights [4, 8]: Xavier bound √(6/12), not the Linear default 1/√8.
        let w = s.linear_blocks[0].weight.value();
        let m = w.data().iter().fold(0f32, |m, x| m.max(x.abs()));
        assert!(m > 0.36 && m <= (0.5f32).sqrt(), "{m}");
    }

    #[test]
    fn dart_vae_stack_has_pytorchs_parameter_count() {
        // DART's VAE stack: 7 layers of width 256, ff 1024, 4 heads (METHOD-NOTES §1.2).
        let cfg = EncoderLayerConfig {
            d_model: 256,
            heads: 4,
            ff: 1024,
            ..layer()
        };
        let s = SkipTransformer::new(cfg, 7, &mut SeededRng::new(0));
        let (c, f) = (256, 1024);
        let per_layer = (3 * c * c + 3 * c) + (c * c + c) + (f * c + f) + (c * f + c) + 4 * c;
        let want = 7 * per_layer + 3 * (2 * c * c + c) + 2 * c;
        assert_eq!(crate::nn::module::count_params(&s), want);
        assert_eq!(want, 5_922_816);
    }

    #[test]
    fn skips_pair_input_blocks_with_output_blocks_in_reverse() {
        let s = SkipTransformer::new(layer(), 5, &mut SeededRng::new(2));
        let ctx = Ctx::eval();
        let x = Var::constant(Tensor::randn(&[2, 3, 4], 3));
        // The same computation written out by hand.
        let a0 = s.input_blocks[0].forward(&ctx, &x, None);
        let a1 = s.input_blocks[1].forward(&ctx, &a0, None);
        let m = s.middle_block.forward(&ctx, &a1, None);
        let o0 = s.output_blocks[0].forward(
            &ctx,
            &s.linear_blocks[0].forward(&concat(&[&m, &a1], 2)),
            None,
        );
        let o1 = s.output_blocks[1].forward(
            &ctx,
            &s.linear_blocks[1].forward(&concat(&[&o0, &a0], 2)),
            None,
        );
        let want = s.norm.forward(&o1).value();
        assert_eq!(*s.forward(&ctx, &x, None).value(), *want);
    }

    #[test]
    fn gradient_through_the_whole_stack() {
        let s = SkipTransformer::new(layer(), 3, &mut SeededRng::new(4));
        let x = Tensor::randn(&[1, 3, 4], 5);
        let mask = [false, false, true];
        assert_gradients(
            "skip transformer",
            |v| s.forward(&Ctx::eval(), &v[0], Some(&mask)),
            &[&x],
        );
    }

    #[test]
    fn forward_rows_gives_the_rows_of_the_whole_stack() {
        let mask = [
            false, true, false, false, false, false, false, true, false, false, false, false,
        ];
        for layers in [1, 3, 5] {
            let s = SkipTransformer::new(layer(), layers, &mut SeededRng::new(6));
            let x = Var::constant(Tensor::randn(&[2, 6, 4], 7));
            let full = s.forward(&Ctx::eval(), &x, Some(&mask)).value();
            let part = s.forward_rows(&Ctx::eval(), &x, Some(&mask), 2, 3).value();
            assert_eq!(part.shape(), &[2, 3, 4]);
            for b in 0..2 {
                let want = &full.data()[(b * 6 + 2) * 4..(b * 6 + 5) * 4];
                assert_eq!(want, &part.data()[b * 12..(b + 1) * 12], "{layers} layers");
            }
        }
    }
}
