//! `MultiheadAttention` with PyTorch's packed parameter layout, so weights map
//! one to one onto `nn.MultiheadAttention` (batch_first) names:
//!
//! | name | shape | role |
//! |---|---|---|
//! | `in_proj_weight` | `[3E, E]` | rows `0..E` = W_q, `E..2E` = W_k, `2E..3E` = W_v, each `[out, in]` |
//! | `in_proj_bias` | `[3E]` | b_q, b_k, b_v |
//! | `out_proj.weight`, `out_proj.bias` | `[E, E]`, `[E]` | output projection |
//!
//! Layout: query `[B, Tq, E]`, key/value `[B, Tk, E]`, key-padding mask
//! `[B, Tk]` with `true` = ignore that key (PyTorch's convention); output
//! `[B, Tq, E]`. With H heads of width `dh = E / H`:
//!
//! ```text
//! q = query·W_qᵀ + b_q,  k = key·W_kᵀ + b_k,  v = value·W_vᵀ + b_v
//! head_h = softmax(q_h k_hᵀ / √dh, keys masked) · v_h       (dropout on the weights in training)
//! out = concat_h(head_h) · W_oᵀ + b_o
//! ```
//!
//! Self-attention projects q, k and v with one GEMM against the whole packed
//! weight and the attention reads them in place from that `[B, T, 3E]` result;
//! cross-attention (keys and values from one memory) projects the query with
//! the first E rows and the memory with the other 2E rows in one GEMM;
//! [`MultiheadAttention::forward_qkv`] takes separate keys and values.

use super::dropout::Dropout;
use super::init;
use super::linear::Linear;
use super::module::{Ctx, Module, ParamVisitor};
use crate::autograd::{
    attention_packed, attention_q_kv, attention_qkv, needs_grad, AttentionMasks, Var,
};
use crate::tensor::gemm::{gemm, Transpose};
use crate::tensor::{SeededRng, Tensor};

/// Multi-head attention (self or cross), `nn.MultiheadAttention(E, H, dropout, batch_first=True)`.
pub struct MultiheadAttention {
    /// `[3E, E]`: W_q, W_k, W_v stacked.
    pub in_proj_weight: Var,
    /// `[3E]`: b_q, b_k, b_v stacked.
    pub in_proj_bias: Var,
    /// `Linear(E → E)`.
    pub out_proj: Linear,
    /// Number of heads H.
    pub heads: usize,
    /// Dropout on the attention weights (training only).
    pub dropout: Dropout,
}

impl MultiheadAttention {
    /// PyTorch's init: `in_proj_weight` Xavier-uniform over `[3E, E]`, biases
    /// zero, `out_proj.weight` the default Linear init. Panics unless H divides E.
    pub fn new(
        embed: usize,
        heads: usize,
        dropout: f32,
        rng: &mut SeededRng,
    ) -> MultiheadAttention {
        assert!(
            heads > 0 && embed.is_multiple_of(heads),
            "MultiheadAttention: {heads} heads do not divide width {embed}"
        );
        let in_proj_weight = Var::param(init::xavier_uniform(3 * embed, embed, rng));
        let mut out_proj = Linear::new(embed, embed, true, rng);
        out_proj.bias = Some(Var::param(Tensor::zeros(&[embed])));
        MultiheadAttention {
            in_proj_weight,
            in_proj_bias: Var::param(Tensor::zeros(&[3 * embed])),
            out_proj,
            heads,
            dropout: Dropout::new(dropout),
        }
    }

    /// The width E.
    pub fn embed(&self) -> usize {
        self.in_proj_weight.shape()[1]
    }

    /// `x·Wᵀ + b` with rows `start..start+len` of the packed weight and bias.
    /// The whole range (self-attention's q, k, v) uses the packed weight as it is: a
    /// narrow would copy all 3E×E weights (and, in training, scatter their gradient back)
    /// for nothing.
    /// Without gradients (inference) a part of the weight is read in place too: its rows
    /// are one contiguous block of the row-major `[3E, E]` weight, so no copy is needed,
    /// and the bias-then-accumulate GEMM is the one [`Var::linear`] runs (the same bits).
    fn project(&self, x: &Var, start: usize, len: usize) -> Var {
        if start == 0 && len == self.in_proj_weight.shape()[0] {
            return x.linear(&self.in_proj_weight, Some(&self.in_proj_bias));
        }
        if !needs_grad(&[x, &self.in_proj_weight, &self.in_proj_bias]) {
            let (w, bias, xv) = (
                self.in_proj_weight.value(),
                self.in_proj_bias.value(),
                x.value(),
            );
            let e = self.embed();
            let rows = xv.numel() / e;
            let mut y = Vec::with_capacity(rows * len);
            for _ in 0..rows {
                y.extend_from_slice(&bias.data()[start..start + len]);
            }
            let packed = crate::autograd::packed_weights::try_linear_rows(
                rows,
                xv.data(),
                &self.in_proj_weight,
                &w,
                start,
                len,
                &mut y,
                true,
            );
            if !packed {
                let w = &w.data()[start * e..(start + len) * e];
                gemm(
                    rows,
                    e,
                    len,
                    xv.data(),
                    Transpose::N,
                    w,
                    Transpose::T,
                    &mut y,
                    true,
                );
            }
            let mut shape = xv.shape().to_vec();
            *shape.last_mut().expect("x is [B, T, E]") = len;
            return Var::untracked(Tensor::from_vec(y, &shape));
        }
        let w = self.in_proj_weight.narrow(0, start, len);
        let b = self.in_proj_bias.narrow(0, start, len);
        x.linear(&w, Some(&b))
    }

    /// Self-attention of `x` `[B, T, E]` over itself.
    pub fn forward_self(&self, ctx: &Ctx, x: &Var, key_padding: Option<&[bool]>) -> Var {
        let e = self.embed();
        self.check("x", x);
        let qkv = self.project(x, 0, 3 * e);
        let (b, t) = (x.shape()[0], x.shape()[1]);
        let (masks, p, seed) = self.attention_args(ctx, b, t, key_padding);
        let heads = attention_qkv(&qkv, self.heads, masks, p, seed);
        self.out_proj.forward(&heads)
    }

    /// The last token's row `[B, 1, E]` of [`MultiheadAttention::forward_self`] on `x`
    /// `[B, T, E]` (no key-padding mask), for a caller that reads only that token (the
    /// denoiser's last block in generation). Keys and values of all T tokens, the
    /// query of the last one: each query row is computed on its own, so these are the
    /// bits of the full call's last row. Inference only (no gradients flow through it).
    pub fn forward_self_last(&self, ctx: &Ctx, x: &Var) -> Var {
        let e = self.embed();
        self.check("x", x);
        assert!(
            !needs_grad(&[x, &self.in_proj_weight, &self.in_proj_bias]),
            "MultiheadAttention::forward_self_last: inference only (call it under no_grad)"
        );
        let qkv = self.project(x, 0, 3 * e).value();
        let (b, t) = (x.shape()[0], x.shape()[1]);
        let mut q = Vec::with_capacity(b * e);
        let mut kv = Vec::with_capacity(b * t * 2 * e);
        for blk in qkv.data().chunks_exact(t * 3 * e) {
            q.extend_from_slice(&blk[(t - 1) * 3 * e..(t - 1) * 3 * e + e]);
            for row in blk.chunks_exact(3 * e) {
                kv.extend_from_slice(&row[e..]);
            }
        }
        let q = Var::constant(Tensor::from_vec(q, &[b, 1, e]));
        let kv = Var::constant(Tensor::from_vec(kv, &[b, t, 2 * e]));
        let (masks, p, seed) = self.attention_args(ctx, b, t, None);
        let heads = attention_q_kv(&q, &kv, self.heads, masks, p, seed);
        self.out_proj.forward(&heads)
    }

    /// Cross-attention of `query` `[B, Tq, E]` over `memory` `[B, Tk, E]`
    /// (keys and values both from `memory`, as a decoder attends to an encoder).
    pub fn forward_cross(
        &self,
        ctx: &Ctx,
        query: &Var,
        memory: &Var,
        key_padding: Option<&[bool]>,
    ) -> Var {
        self.check("query", query);
        self.check("memory", memory);
        assert_eq!(
            query.shape()[0],
            memory.shape()[0],
            "MultiheadAttention: query {:?} and memory {:?} differ in batch",
            query.shape(),
            memory.shape()
        );
        let kv = self.memory_kv(memory);
        self.forward_cross_kv(ctx, query, &kv, key_padding)
    }

    /// The packed keys and values `[B, Tk, 2E]` of `memory` `[B, Tk, E]`: what
    /// [`MultiheadAttention::forward_cross`] projects the memory into. A caller that
    /// attends to the same memory many times (the diffusion steps of one window)
    /// projects it once and passes the result to
    /// [`MultiheadAttention::forward_cross_kv`].
    pub fn memory_kv(&self, memory: &Var) -> Var {
        let e = self.embed();
        self.check("memory", memory);
        self.project(memory, e, 2 * e)
    }

    /// Cross-attention of `query` `[B, Tq, E]` over pre-projected keys and values
    /// `kv` `[B, Tk, 2E]` from [`MultiheadAttention::memory_kv`].
    pub fn forward_cross_kv(
        &self,
        ctx: &Ctx,
        query: &Var,
        kv: &Var,
        key_padding: Option<&[bool]>,
    ) -> Var {
        let e = self.embed();
        self.check("query", query);
        assert!(
            kv.shape().len() == 3 && kv.shape()[0] == query.shape()[0] && kv.shape()[2] == 2 * e,
            "MultiheadAttention: query {:?} and packed keys/values {:?} do not agree",
            query.shape(),
            kv.shape()
        );
        let q = self.project(query, 0, e);
        let (b, tk) = (kv.shape()[0], kv.shape()[1]);
        let (masks, p, seed) = self.attention_args(ctx, b, tk, key_padding);
        let heads = attention_q_kv(&q, kv, self.heads, masks, p, seed);
        self.out_proj.forward(&heads)
    }

    /// General attention with separate `key` and `value` `[B, Tk, E]`, as
    /// `nn.MultiheadAttention(query, key, value)`.
    pub fn forward_qkv(
        &self,
        ctx: &Ctx,
        query: &Var,
        key: &Var,
        value: &Var,
        key_padding: Option<&[bool]>,
    ) -> Var {
        let e = self.embed();
        for (what, x) in [("query", query), ("key", key), ("value", value)] {
            self.check(what, x);
        }
        assert!(
            key.shape() == value.shape() && key.shape()[0] == query.shape()[0],
            "MultiheadAttention: query {:?}, key {:?}, value {:?} do not agree",
            query.shape(),
            key.shape(),
            value.shape()
        );
        let q = self.project(query, 0, e);
        let k = self.project(key, e, e);
        let v = self.project(value, 2 * e, e);
        let (b, tk) = (key.shape()[0], key.shape()[1]);
        let (masks, p, seed) = self.attention_args(ctx, b, tk, key_padding);
        let heads = attention_packed(&q, &k, &v, self.heads, masks, p, seed);
        self.out_proj.forward(&heads)
    }

    fn check(&self, what: &str, x: &Var) {
        assert!(
            x.shape().len() == 3 && x.shape()[2] == self.embed(),
            "MultiheadAttention: {what} {:?} is not [B, T, {}]",
            x.shape(),
            self.embed()
        );
    }

    /// The masks, dropout probability and dropout seed of one attention call
    /// over `tk` keys of a batch of `b`.
    fn attention_args<'m>(
        &self,
        ctx: &Ctx,
        b: usize,
        tk: usize,
        key_padding: Option<&'m [bool]>,
    ) -> (AttentionMasks<'m>, f32, u64) {
        if let Some(m) = key_padding {
            assert_eq!(
                m.len(),
                b * tk,
                "MultiheadAttention: key-padding mask of {} entries is not [B={b}, Tk={tk}]",
                m.len()
            );
        }
        let masks = AttentionMasks {
            key_padding,
            additive: None,
        };
        let p = self.dropout.active_p(ctx);
        let seed = if p > 0.0 { ctx.next_seed() } else { 0 };
        (masks, p, seed)
    }
}

impl Module for MultiheadAttention {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.param("in_proj_weight", &self.in_proj_weight);
        v.param("in_proj_bias", &self.in_proj_bias);
        v.child("out_proj", &self.out_proj);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::nn::module::named_params;

    fn mha(v: &[Var]) -> MultiheadAttention {
        MultiheadAttention {
            in_proj_weight: v[0].clone(),
            in_proj_bias: v[1].clone(),
            out_proj: Linear {
                weight: v[2].clone(),
                bias: Some(v[3].clone()),
            },
            heads: 2,
            dropout: Dropout::new(0.0),
        }
    }

    fn weights() -> [Tensor; 4] {
        [
            Tensor::randn(&[12, 4], 1).scale(0.5),
            Tensor::randn(&[12], 2),
            Tensor::randn(&[4, 4], 3).scale(0.5),
            Tensor::randn(&[4], 4),
        ]
    }

    #[test]
    fn names_match_pytorch() {
        let m = MultiheadAttention::new(8, 2, 0.1, &mut SeededRng::new(0));
        let names: Vec<String> = named_params(&m, "self_attn")
            .into_iter()
            .map(|p| p.0)
            .collect();
        assert_eq!(
            names,
            [
                "self_attn.in_proj_weight",
                "self_attn.in_proj_bias",
                "self_attn.out_proj.weight",
                "self_attn.out_proj.bias"
            ]
        );
        assert!(m.in_proj_bias.value().data().iter().all(|&b| b == 0.0));
    }

    #[test]
    fn self_attention_equals_cross_attention_over_itself_and_masks_keys() {
        let w = weights();
        let vars: Vec<Var> = w.iter().map(|t| Var::constant(t.clone())).collect();
        let m = mha(&vars);
        let x = Var::constant(Tensor::randn(&[2, 3, 4], 5));
        let ctx = Ctx::eval();
        let a = m.forward_self(&ctx, &x, None).value();
        let b = m.forward_cross(&ctx, &x, &x, None).value();
        let c = m.forward_qkv(&ctx, &x, &x, &x, None).value();
        for other in [&b, &c] {
            let err = a
                .data()
                .iter()
                .zip(other.data())
                .fold(0f32, |e, (p, q)| e.max((p - q).abs()));
            assert!(err < 1e-6, "{err}");
        }
        // Changing a padded key's content changes nothing.
        let mask = [false, false, true, false, false, true];
        let mem = Tensor::randn(&[2, 3, 4], 6);
        let mut mem2 = mem.clone();
        mem2.data_mut()[2 * 4] += 10.0;
        let q = Var::constant(Tensor::randn(&[2, 2, 4], 7));
        let y1 = m
            .forward_cross(&ctx, &q, &Var::constant(mem), Some(&mask))
            .value();
        let y2 = m
            .forward_cross(&ctx, &q, &Var::constant(mem2), Some(&mask))
            .value();
        assert_eq!(*y1, *y2);
    }

    #[test]
    fn gradients_of_inputs_and_all_weights() {
        let [a, b, c, d] = weights();
        let q = Tensor::randn(&[2, 2, 4], 8);
        let mem = Tensor::randn(&[2, 3, 4], 9);
        let mask = [false, true, false, false, false, true];
        assert_gradients(
            "mha cross",
            |v| mha(&v[2..]).forward_cross(&Ctx::eval(), &v[0], &v[1], Some(&mask)),
            &[&q, &mem, &a, &b, &c, &d],
        );
        assert_gradients(
            "mha separate key and value",
            |v| mha(&v[3..]).forward_qkv(&Ctx::eval(), &v[0], &v[1], &v[2], Some(&mask)),
            &[&q, &mem, &mem.scale(-0.5), &a, &b, &c, &d],
        );
        assert_gradients(
            "mha self",
            |v| mha(&v[1..]).forward_self(&Ctx::eval(), &v[0], None),
            &[&mem, &a, &b, &c, &d],
        );
    }

    #[test]
    fn inference_paths_give_the_bits_of_the_recorded_ones() {
        // Weights that want gradients take the recorded paths (a narrow of the packed
        // weight, the full self-attention); under no_grad the same calls read the weight
        // in place and `forward_self_last` computes one query row.
        let vars: Vec<Var> = weights().into_iter().map(Var::param).collect();
        let m = mha(&vars);
        let ctx = Ctx::eval();
        let x = Var::constant(Tensor::randn(&[3, 5, 4], 10));
        let mem = Var::constant(Tensor::randn(&[3, 7, 4], 11));
        let (cross, full) = (
            m.forward_cross(&ctx, &x, &mem, None).value(),
            m.forward_self(&ctx, &x, None).value(),
        );
        crate::autograd::clear_tape();
        let (cross_ng, last) = crate::autograd::no_grad(|| {
            let c = m.forward_cross(&ctx, &x, &mem, None).value();
            (c, m.forward_self_last(&ctx, &x).value())
        });
        assert_eq!(cross.data(), cross_ng.data());
        assert_eq!(last.shape(), &[3, 1, 4]);
        for b in 0..3 {
            assert_eq!(
                &full.data()[(b * 5 + 4) * 4..(b * 5 + 5) * 4],
                &last.data()[b * 4..(b + 1) * 4],
                "batch entry {b}"
            );
        }
    }
}
