//! One post-norm transformer encoder block built from autograd ops only, shared by the
//! end-to-end gradient check (tests/autograd_block.rs), the determinism test and the
//! encoder-block bench (`#[path]`-included, so it is compiled into each of them).
//!
//! It mirrors PyTorch's `nn.TransformerEncoderLayer(batch_first=True, norm_first=False,
//! activation="gelu")`:
//! ```text
//! a  = MHA(x)                       (fused q|k|v in-projection, fused attention, out projection)
//! x1 = LN1(x + Dropout(a))
//! f  = W2 · Dropout(GELU(W1 · x1 + b1)) + b2
//! y  = LN2(x1 + Dropout(f))
//! ```
//! with dropout also on the attention weights. Layout: x and y are `[B, T, D]`.

#![allow(dead_code)]

use hint::autograd::{attention_qkv, AttentionMasks, Var};
use hint::tensor::Tensor;

/// Parameters of one block, PyTorch-style shapes (`weight` is `[out, in]`).
pub struct EncoderBlock {
    /// Number of attention heads.
    pub heads: usize,
    /// The fused query|key|value projection `[3·D, D]` (PyTorch's `in_proj_weight`), the
    /// output projection, and their biases.
    pub w_in: Var,
    pub b_in: Var,
    pub wo: Var,
    pub bo: Var,
    /// LayerNorm after the attention residual.
    pub ln1_g: Var,
    pub ln1_b: Var,
    /// Feed-forward layers `[ff, D]` and `[D, ff]`.
    pub w1: Var,
    pub b1: Var,
    pub w2: Var,
    pub b2: Var,
    /// LayerNorm after the feed-forward residual.
    pub ln2_g: Var,
    pub ln2_b: Var,
}

fn weight(out: usize, inp: usize, seed: u64) -> Var {
    let s = 1.0 / (inp as f32).sqrt();
    Var::param(Tensor::randn(&[out, inp], seed).map(|v| v * s))
}

fn small(n: usize, seed: u64, around: f32) -> Var {
    Var::param(Tensor::randn(&[n], seed).map(|v| around + 0.1 * v))
}

fn linear(x: &Var, w: &Var, b: &Var) -> Var {
    x.linear(w, Some(b))
}

impl EncoderBlock {
    /// A block of width `d` with `heads` heads and feed-forward width `ff`, seeded.
    pub fn new(d: usize, heads: usize, ff: usize, seed: u64) -> EncoderBlock {
        EncoderBlock {
            heads,
            w_in: weight(3 * d, d, seed),
            b_in: small(3 * d, seed + 1, 0.0),
            wo: weight(d, d, seed + 6),
            bo: small(d, seed + 7, 0.0),
            ln1_g: small(d, seed + 8, 1.0),
            ln1_b: small(d, seed + 9, 0.0),
            w1: weight(ff, d, seed + 10),
            b1: small(ff, seed + 11, 0.0),
            w2: weight(d, ff, seed + 12),
            b2: small(d, seed + 13, 0.0),
            ln2_g: small(d, seed + 14, 1.0),
            ln2_b: small(d, seed + 15, 0.0),
        }
    }

    /// Every parameter, in a fixed order.
    pub fn params(&self) -> Vec<&Var> {
        vec![
            &self.w_in,
            &self.b_in,
            &self.wo,
            &self.bo,
            &self.ln1_g,
            &self.ln1_b,
            &self.w1,
            &self.b1,
            &self.w2,
            &self.b2,
            &self.ln2_g,
            &self.ln2_b,
        ]
    }

    /// Rebuilds the block around other parameter values (for finite differences).
    pub fn with_params(&self, p: &[Var]) -> EncoderBlock {
        EncoderBlock {
            heads: self.heads,
            w_in: p[0].clone(),
            b_in: p[1].clone(),
            wo: p[2].clone(),
            bo: p[3].clone(),
            ln1_g: p[4].clone(),
            ln1_b: p[5].clone(),
            w1: p[6].clone(),
            b1: p[7].clone(),
            w2: p[8].clone(),
            b2: p[9].clone(),
            ln2_g: p[10].clone(),
            ln2_b: p[11].clone(),
        }
    }

    /// `y = block(x)` for `x` `[B, T, D]`, dropout probability `p` everywhere (0 = eval),
    /// streams derived from `seed`, optional key padding `[B, T]` (true = ignore).
    pub fn forward(&self, x: &Var, p: f32, seed: u64, key_padding: Option<&[bool]>) -> Var {
        let masks = AttentionMasks {
            key_padding,
            additive: None,
        };
        let qkv = linear(x, &self.w_in, &self.b_in);
        let a = attention_qkv(&qkv, self.heads, masks, p, seed);
        let a = linear(&a, &self.wo, &self.bo).dropout(p, seed + 1);
        let x1 = x
            .add(&a)
            .layer_norm(Some(&self.ln1_g), Some(&self.ln1_b), 1e-5);
        let h = linear(&x1, &self.w1, &self.b1).gelu().dropout(p, seed + 2);
        let f = linear(&h, &self.w2, &self.b2).dropout(p, seed + 3);
        x1.add(&f)
            .layer_norm(Some(&self.ln2_g), Some(&self.ln2_b), 1e-5)
    }
}
