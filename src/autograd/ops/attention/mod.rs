//! Scaled-dot-product attention as one fused op with its own backward.
//!
//! For each batch entry `b` and head `h` (all shapes row-major):
//! ```text
//! S = Q Kᵀ / √dh + additive[Tq, Tk]   (-inf where key_padding[b, k] is true)
//! P = softmax_rows(S)                 (a row with every key hidden gives zeros)
//! P̃ = P ⊙ keep / (1 - p)              (dropout on the attention weights, optional)
//! O = P̃ V
//! ```
//! Backward, from `dO`: `dV = P̃ᵀ dO`, `dP̃ = dO Vᵀ`, `dP = dP̃ ⊙ keep / (1 - p)`,
//! `dS = P ⊙ (dP - ⟨dP, P⟩_row)`, `dQ = dS K / √dh`, `dK = dSᵀ Q / √dh`.
//! Only `P` (`[B, heads, Tq, Tk]`) is saved; the dropout mask is regenerated from its
//! counter-based stream, and nothing of size `Tq·Tk` is kept per op beyond `P`.
//!
//! The maths run in [`core`] (one task per batch entry, heads read in place through
//! strides); this file holds the public entry points, which differ only in where q, k and
//! v are read from. Each gradient has the layout of the tensor its operand was read from
//! and is written there directly (a fused `[B, T, 3·E]` input gets one fused gradient).
//!
//! Four entry points are offered:
//! - [`scaled_dot_product_attention`]: `q` `[B, heads, Tq, dh]`, `k`/`v` `[B, heads, Tk, dh]`,
//!   output `[B, heads, Tq, dh]` (PyTorch's `F.scaled_dot_product_attention`);
//! - [`attention_packed`]: `q` `[B, Tq, heads·dh]`, `k`/`v` `[B, Tk, heads·dh]`, output
//!   `[B, Tq, heads·dh]`, i.e. straight out of and back into Linear layers, which saves the
//!   split-heads and merge-heads copies;
//! - [`attention_qkv`]: self-attention from one fused `[B, T, 3·heads·dh]` projection;
//! - [`attention_q_kv`]: cross-attention from `q` and one fused `[B, Tk, 2·heads·dh]`.
//!
//! The dropout draw of weight `(b, h, i, j)` is element `((b·heads + h)·Tq + i)·Tk + j` of
//! the stream `seed`, exactly what [`Var::dropout`] would draw on a `[B, heads, Tq, Tk]`
//! tensor, so the fused op can be checked against the composition of primitive ops.
//!
//! Parallelism: each batch entry is one task on the rayon pool (its block of q, k, v, the
//! output and the gradients is contiguous in both layouts); the task runs its heads' small
//! GEMMs on one thread, reading each head in place through strides, so nothing is gathered
//! or permuted and the bits do not depend on the thread count.

mod core;

use self::core::{backward_core, check_masks, forward_core, Dims, Operand};
use crate::autograd::tape::{needs_grad, Var};
use crate::tensor::Tensor;

/// The masks of one attention call.
#[derive(Clone, Copy, Debug, Default)]
pub struct AttentionMasks<'a> {
    /// `[B, Tk]`, `true` = this key is padding and is ignored (PyTorch's
    /// `key_padding_mask` convention).
    pub key_padding: Option<&'a [bool]>,
    /// `[Tq, Tk]`, added to the scores before the softmax (`-inf` hides), e.g. causal.
    pub additive: Option<&'a Tensor>,
}

/// Attention over three separate tensors in the standard layout of `d`.
fn separate(q: &Var, k: &Var, v: &Var, d: Dims, masks: AttentionMasks, p: f32, seed: u64) -> Var {
    let masks = check_masks(&d, masks);
    let (qv, kv, vv) = (q.value(), k.value(), v.value());
    let ops = [d.alone(); 3];
    let (out, probs) = forward_core([&qv, &kv, &vv], ops, &d, &masks, p, seed);
    let y = Tensor::from_vec(out, q.shape());
    if !needs_grad(&[q, k, v]) {
        return Var::untracked(y);
    }
    let wants = [q.requires_grad(), k.requires_grad(), v.requires_grad()];
    let (q_shape, k_shape) = (q.shape().to_vec(), k.shape().to_vec());
    Var::from_op(y, &[q, k, v], move |g| {
        let mut bufs = backward_core([&qv, &kv, &vv], ops, [0, 1, 2], &d, &probs, &g, p, seed);
        let (dv, dk, dq) = (bufs.pop(), bufs.pop(), bufs.pop());
        // backward_core returns one gradient per distinct input slot: 3 for [0, 1, 2].
        let why = "backward_core returns one gradient per input slot";
        let (dq, dk, dv) = (dq.expect(why), dk.expect(why), dv.expect(why));
        vec![
            wants[0].then(|| Tensor::from_vec(dq, &q_shape)),
            wants[1].then(|| Tensor::from_vec(dk, &k_shape)),
            wants[2].then(|| Tensor::from_vec(dv, &k_shape)),
        ]
    })
}

fn check_kv(op: &str, k: &Var, v: &Var) {
    assert_eq!(
        k.shape(),
        v.shape(),
        "{op}: k shape {:?} and v shape {:?} differ",
        k.shape(),
        v.shape()
    );
}

/// Fused attention over `q` `[B, heads, Tq, dh]`, `k`/`v` `[B, heads, Tk, dh]`, returning
/// `[B, heads, Tq, dh]`; dropout with probability `p` (0 = none) on the attention weights.
pub fn scaled_dot_product_attention(
    q: &Var,
    k: &Var,
    v: &Var,
    masks: AttentionMasks,
    p: f32,
    seed: u64,
) -> Var {
    let op = "scaled_dot_product_attention";
    check_kv(op, k, v);
    let (qs, ks) = (q.shape(), k.shape());
    assert!(
        qs.len() == 4 && ks.len() == 4 && qs[0] == ks[0] && qs[1] == ks[1] && qs[3] == ks[3],
        "{op}: q shape {qs:?} and k shape {ks:?} are not [B, heads, Tq, dh] and [B, heads, Tk, dh]"
    );
    let d = Dims {
        b: qs[0],
        h: qs[1],
        tq: qs[2],
        tk: ks[2],
        dh: qs[3],
        packed: false,
    };
    separate(q, k, v, d, masks, p, seed)
}

/// The dims of packed attention with `heads` heads over `q` `[B, Tq, ·]` and keys
/// `[B, Tk, ·]` of embedding width `e`, checking the shapes.
fn packed_dims(op: &str, qs: &[usize], ks: &[usize], e: usize, heads: usize) -> Dims {
    assert!(
        qs.len() == 3 && ks.len() == 3 && qs[0] == ks[0] && heads > 0 && e.is_multiple_of(heads),
        "{op}: q shape {qs:?} and k shape {ks:?} are not [B, Tq, ·] and [B, Tk, ·] \
         with an embedding of {e} split into {heads} heads"
    );
    Dims {
        b: qs[0],
        h: heads,
        tq: qs[1],
        tk: ks[1],
        dh: e / heads,
        packed: true,
    }
}

/// Fused attention over `q` `[B, Tq, heads·dh]`, `k`/`v` `[B, Tk, heads·dh]` with `heads`
/// heads, returning `[B, Tq, heads·dh]` (heads side by side, as the output projection
/// wants them); dropout with probability `p` (0 = none) on the attention weights.
pub fn attention_packed(
    q: &Var,
    k: &Var,
    v: &Var,
    heads: usize,
    masks: AttentionMasks,
    p: f32,
    seed: u64,
) -> Var {
    let op = "attention_packed";
    check_kv(op, k, v);
    let e = q.shape().last().copied().unwrap_or(0);
    assert_eq!(
        k.shape().last(),
        Some(&e),
        "{op}: q shape {:?} and k shape {:?} differ in width",
        q.shape(),
        k.shape()
    );
    let d = packed_dims(op, q.shape(), k.shape(), e, heads);
    separate(q, k, v, d, masks, p, seed)
}

/// Self-attention straight from a fused input projection: `qkv` `[B, T, 3·E]` holds q, k
/// and v side by side (PyTorch's `in_proj` order), each `E = heads·dh` wide; returns
/// `[B, T, E]`. Reads the three in place and returns one `[B, T, 3·E]` gradient, so no
/// split copies (and no zero-padded gradients of `narrow`) are made.
pub fn attention_qkv(qkv: &Var, heads: usize, masks: AttentionMasks, p: f32, seed: u64) -> Var {
    let op = "attention_qkv";
    let s = qkv.shape();
    let w = s.last().copied().unwrap_or(0);
    assert!(
        w.is_multiple_of(3),
        "{op}: qkv shape {s:?} is not [B, T, 3·E]"
    );
    let e = w / 3;
    let d = packed_dims(op, s, s, e, heads);
    let masks = check_masks(&d, masks);
    let x = qkv.value();
    let ops = [0, e, 2 * e].map(|col| Operand { width: w, col });
    let (out, probs) = forward_core([&x, &x, &x], ops, &d, &masks, p, seed);
    let y = Tensor::from_vec(out, &[d.b, d.tq, e]);
    if !needs_grad(&[qkv]) {
        return Var::untracked(y);
    }
    Var::from_op(y, &[qkv], move |g| {
        let mut bufs = backward_core([&x, &x, &x], ops, [0, 0, 0], &d, &probs, &g, p, seed);
        vec![bufs.pop().map(|dqkv| Tensor::from_vec(dqkv, x.shape()))]
    })
}

/// Cross-attention straight from fused projections: `q` `[B, Tq, E]` and `kv`
/// `[B, Tk, 2·E]` holding k then v side by side; returns `[B, Tq, E]`, reading k and v in
/// place and returning one `[B, Tk, 2·E]` gradient for `kv`.
pub fn attention_q_kv(
    q: &Var,
    kv: &Var,
    heads: usize,
    masks: AttentionMasks,
    p: f32,
    seed: u64,
) -> Var {
    let op = "attention_q_kv";
    let e = q.shape().last().copied().unwrap_or(0);
    assert_eq!(
        kv.shape().last(),
        Some(&(2 * e)),
        "{op}: kv shape {:?} is not [B, Tk, 2·E] for q shape {:?}",
        kv.shape(),
        q.shape()
    );
    let d = packed_dims(op, q.shape(), kv.shape(), e, heads);
    let masks = check_masks(&d, masks);
    let (qv, kvv) = (q.value(), kv.value());
    let ops = [
        d.alone(),
        Operand {
            width: 2 * e,
            col: 0,
        },
        Operand {
            width: 2 * e,
            col: e,
        },
    ];
    let (out, probs) = forward_core([&qv, &kvv, &kvv], ops, &d, &masks, p, seed);
    let y = Tensor::from_vec(out, q.shape());
    if !needs_grad(&[q, kv]) {
        return Var::untracked(y);
    }
    let wants = [q.requires_grad(), kv.requires_grad()];
    Var::from_op(y, &[q, kv], move |g| {
        let mut bufs = backward_core([&qv, &kvv, &kvv], ops, [0, 1, 1], &d, &probs, &g, p, seed);
        // Slots [0, 1, 1]: k and v share slot 1, so there are two gradients, dq and dkv.
        let why = "backward_core returns one gradient per input slot";
        let (dkv, dq) = (bufs.pop().expect(why), bufs.pop().expect(why));
        vec![
            wants[0].then(|| Tensor::from_vec(dq, qv.shape())),
            wants[1].then(|| Tensor::from_vec(dkv, kvv.shape())),
        ]
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::tensor::Transpose;

    /// The same attention from primitive ops: matmul, scale, additive mask, softmax,
    /// dropout, matmul.
    fn composed(q: &Var, k: &Var, v: &Var, masks: AttentionMasks, p: f32, seed: u64) -> Var {
        let (b, h, tq, dh) = (q.shape()[0], q.shape()[1], q.shape()[2], q.shape()[3]);
        let tk = k.shape()[2];
        let mut m = vec![0.0f32; b * tq * tk];
        for bi in 0..b {
            for i in 0..tq {
                for j in 0..tk {
                    let mut x = masks.additive.map_or(0.0, |a| a.data()[i * tk + j]);
                    if masks.key_padding.is_some_and(|kp| kp[bi * tk + j]) {
                        x = f32::NEG_INFINITY;
                    }
                    m[(bi * tq + i) * tk + j] = x;
                }
            }
        }
        let mask = Var::constant(Tensor::from_vec(m, &[b, 1, tq, tk]));
        let s = q
            .matmul_t(k, Transpose::N, Transpose::T)
            .mul_scalar(1.0 / (dh as f32).sqrt())
            .add(&mask);
        let _ = h;
        s.softmax().dropout(p, seed).matmul(v)
    }

    fn inputs(b: usize, h: usize, tq: usize, tk: usize, dh: usize) -> [Tensor; 3] {
        [
            Tensor::randn(&[b, h, tq, dh], 1),
            Tensor::randn(&[b, h, tk, dh], 2),
            Tensor::randn(&[b, h, tk, dh], 3),
        ]
    }

    fn masks_for(b: usize, tq: usize, tk: usize) -> (Vec<bool>, Tensor) {
        // Batch 0 hides its last two keys; batch 1 hides every key (all-zero output rows).
        let mut pad = vec![false; b * tk];
        pad[tk - 2..tk].fill(true);
        if b > 1 {
            pad[tk..2 * tk].fill(true);
        }
        // Causal-style additive mask with a finite ramp elsewhere.
        let mut a = Tensor::zeros(&[tq, tk]);
        for i in 0..tq {
            for j in 0..tk {
                a.data_mut()[i * tk + j] = if j > i + 1 {
                    f32::NEG_INFINITY
                } else {
                    0.1 * j as f32
                };
            }
        }
        (pad, a)
    }

    fn assert_close(a: &Tensor, b: &Tensor, what: &str) {
        assert_eq!(a.shape(), b.shape(), "{what}");
        for (i, (x, y)) in a.data().iter().zip(b.data()).enumerate() {
            assert!(
                (x - y).abs() <= 1e-5 + 1e-4 * y.abs(),
                "{what}: element {i}: {x} vs {y}"
            );
        }
    }

    #[test]
    fn fused_matches_composition_values_and_gradients() {
        let (b, h, tq, tk, dh) = (2, 3, 5, 6, 4);
        let [q, k, v] = inputs(b, h, tq, tk, dh);
        let (pad, add) = masks_for(b, tq, tk);
        let cases = [
            (AttentionMasks::default(), 0.0),
            (
                AttentionMasks {
                    key_padding: Some(&pad),
                    additive: None,
                },
                0.0,
            ),
            (
                AttentionMasks {
                    key_padding: Some(&pad),
                    additive: Some(&add),
                },
                0.25,
            ),
        ];
        for (ci, (masks, p)) in cases.into_iter().enumerate() {
            let run = |fused: bool| {
                let vars = [
                    Var::param(q.clone()),
                    Var::param(k.clone()),
                    Var::param(v.clone()),
                ];
                let y = if fused {
                    scaled_dot_product_attention(&vars[0], &vars[1], &vars[2], masks, p, 9)
                } else {
                    composed(&vars[0], &vars[1], &vars[2], masks, p, 9)
                };
                let r = Tensor::randn(y.shape(), 5);
                let value = (*y.value()).clone();
                let g = y.backward_with(r);
                let grads: Vec<Tensor> = vars.iter().map(|x| g.get(x).unwrap().clone()).collect();
                (value, grads)
            };
            let (yf, gf) = run(true);
            let (yc, gc) = run(false);
            assert_close(&yf, &yc, &format!("case {ci} output"));
            for (j, (a, c)) in gf.iter().zip(&gc).enumerate() {
                assert_close(a, c, &format!("case {ci} gradient {j}"));
            }
            if ci == 2 {
                // Batch 1 has every key hidden: its output is exactly zero.
                assert!(yf.data()[h * tq * dh..].iter().all(|&x| x == 0.0));
            }
        }
    }

    #[test]
    fn gradcheck_fused_attention_masked_and_dropout() {
        let (b, h, tq, tk, dh) = (2, 2, 3, 4, 3);
        let [q, k, v] = inputs(b, h, tq, tk, dh);
        let (pad, add) = masks_for(1, tq, tk);
        let pad2 = [pad.clone(), vec![false; tk]].concat();
        let masks = AttentionMasks {
            key_padding: Some(&pad2),
            additive: Some(&add),
        };
        assert_gradients(
            "attention",
            |x| {
                scaled_dot_product_attention(&x[0], &x[1], &x[2], AttentionMasks::default(), 0.0, 0)
            },
            &[&q, &k, &v],
        );
        assert_gradients(
            "attention masked + dropout",
            |x| scaled_dot_product_attention(&x[0], &x[1], &x[2], masks, 0.3, 4),
            &[&q, &k, &v],
        );
    }

    #[test]
    fn packed_layout_matches_heads_layout() {
        let (b, h, tq, tk, dh) = (2, 3, 4, 5, 2);
        let [q, k, v] = inputs(b, h, tq, tk, dh);
        let (pad, _) = masks_for(b, tq, tk);
        let masks = AttentionMasks {
            key_padding: Some(&pad),
            additive: None,
        };
        let pack = |t: &Tensor| {
            t.permute(&[0, 2, 1, 3])
                .into_reshape(&[b, t.shape()[2], h * dh])
        };
        let (qp, kp, vp) = (pack(&q), pack(&k), pack(&v));
        let r = Tensor::randn(&[b, tq, h * dh], 8);
        let vars = [Var::param(qp), Var::param(kp), Var::param(vp)];
        let y = attention_packed(&vars[0], &vars[1], &vars[2], h, masks, 0.2, 3);
        let yv = (*y.value()).clone();
        let g = y.backward_with(r.clone());
        let hv = [Var::param(q), Var::param(k), Var::param(v)];
        let y2 = scaled_dot_product_attention(&hv[0], &hv[1], &hv[2], masks, 0.2, 3);
        assert_eq!(pack(&y2.value()), yv, "same bits in both layouts");
        let g2 = y2.backward_with(r.reshape(&[b, tq, h, dh]).permute(&[0, 2, 1, 3]));
        for j in 0..3 {
            assert_eq!(
                pack(g2.get(&hv[j]).unwrap()),
                *g.get(&vars[j]).unwrap(),
                "gradient {j}"
            );
        }
        assert_gradients(
            "attention packed",
            |x| attention_packed(&x[0], &x[1], &x[2], h, masks, 0.0, 0),
            &[
                &pack(&inputs(b, h, tq, tk, dh)[0]),
                &pack(&inputs(b, h, tq, tk, dh)[1]),
                &pack(&inputs(b, h, tq, tk, dh)[2]),
            ],
        );
    }

    #[test]
    fn fused_projections_match_separate_operands() {
        let (b, h, tq, tk, dh) = (2, 2, 3, 4, 3);
        let e = h * dh;
        let (pad, _) = masks_for(b, tk, tk);
        let masks = AttentionMasks {
            key_padding: Some(&pad),
            additive: None,
        };
        // Self-attention from one [B, T, 3E] tensor against narrowed pieces.
        let qkv = Tensor::randn(&[b, tk, 3 * e], 31);
        let r = Tensor::randn(&[b, tk, e], 32);
        let a = Var::param(qkv.clone());
        let y = attention_qkv(&a, h, masks, 0.2, 5);
        let ga = y.backward_with(r.clone());
        let c = Var::param(qkv.clone());
        let (q, k, v) = (c.narrow(2, 0, e), c.narrow(2, e, e), c.narrow(2, 2 * e, e));
        let y2 = attention_packed(&q, &k, &v, h, masks, 0.2, 5);
        assert_eq!(*y.value(), *y2.value(), "same bits as separate operands");
        let gc = y2.backward_with(r);
        assert_eq!(
            ga.get(&a),
            gc.get(&c),
            "same gradient as narrow + separate operands"
        );
        assert_gradients(
            "attention_qkv",
            |x| attention_qkv(&x[0], h, masks, 0.2, 5),
            &[&qkv],
        );
        // Cross-attention from q and one [B, Tk, 2E] tensor.
        let q = Tensor::randn(&[b, tq, e], 33);
        let kv = Tensor::randn(&[b, tk, 2 * e], 34);
        assert_gradients(
            "attention_q_kv",
            |x| attention_q_kv(&x[0], &x[1], h, masks, 0.1, 6),
            &[&q, &kv],
        );
        let (qa, kva) = (Var::param(q.clone()), Var::param(kv.clone()));
        let y = attention_q_kv(&qa, &kva, h, masks, 0.0, 0);
        let y2 = attention_packed(
            &qa,
            &kva.narrow(2, 0, e),
            &kva.narrow(2, e, e),
            h,
            masks,
            0.0,
            0,
        );
        assert_eq!(*y.value(), *y2.value());
    }
}
