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
//! Two layouts are offered:
//! - [`scaled_dot_product_attention`]: `q` `[B, heads, Tq, dh]`, `k`/`v` `[B, heads, Tk, dh]`,
//!   output `[B, heads, Tq, dh]` (PyTorch's `F.scaled_dot_product_attention`);
//! - [`attention_packed`]: `q` `[B, Tq, heads·dh]`, `k`/`v` `[B, Tk, heads·dh]`, output
//!   `[B, Tq, heads·dh]`, i.e. straight out of and back into Linear layers, which saves the
//!   split-heads and merge-heads copies.
//!
//! The dropout draw of weight `(b, h, i, j)` is element `((b·heads + h)·Tq + i)·Tk + j` of
//! the stream `seed`, exactly what [`Var::dropout`] would draw on a `[B, heads, Tq, Tk]`
//! tensor, so the fused op can be checked against the composition of primitive ops.
//!
//! Parallelism: the `B·heads` heads are independent tasks on the rayon pool; each one runs
//! its small GEMMs on one thread, so the bits do not depend on the thread count.

use std::borrow::Cow;

use rayon::prelude::*;

use super::dropout::fill_keep_mask;
use crate::autograd::tape::{needs_grad, Var};
use crate::tensor::gemm::Transpose;
use crate::tensor::{kernels, Tensor};

/// The masks of one attention call.
#[derive(Clone, Copy, Debug, Default)]
pub struct AttentionMasks<'a> {
    /// `[B, Tk]`, `true` = this key is padding and is ignored (PyTorch's
    /// `key_padding_mask` convention).
    pub key_padding: Option<&'a [bool]>,
    /// `[Tq, Tk]`, added to the scores before the softmax (`-inf` hides), e.g. causal.
    pub additive: Option<&'a Tensor>,
}

#[derive(Clone, Copy, Debug)]
struct Dims {
    b: usize,
    h: usize,
    tq: usize,
    tk: usize,
    dh: usize,
    packed: bool,
}

/// One head's `[T, dh]` rows of a `[B, heads, T, dh]` (borrowed) or `[B, T, heads·dh]`
/// (gathered) buffer.
fn head<'a>(x: &'a [f32], d: &Dims, i: usize, t: usize) -> Cow<'a, [f32]> {
    let dh = d.dh;
    if !d.packed {
        return Cow::Borrowed(&x[i * t * dh..(i + 1) * t * dh]);
    }
    let (bi, hi) = (i / d.h, i % d.h);
    let width = d.h * dh;
    let mut out = Vec::with_capacity(t * dh);
    for r in 0..t {
        let base = (bi * t + r) * width + hi * dh;
        out.extend_from_slice(&x[base..base + dh]);
    }
    Cow::Owned(out)
}

/// `[B, heads, T, dh]` → the caller's layout.
fn to_layout(x: Vec<f32>, d: &Dims, t: usize) -> Tensor {
    let heads = Tensor::from_vec(x, &[d.b, d.h, t, d.dh]);
    if d.packed {
        heads
            .permute(&[0, 2, 1, 3])
            .into_reshape(&[d.b, t, d.h * d.dh])
    } else {
        heads
    }
}

/// `C = alpha·op(A)·op(B)` on the calling thread, for one head's small matrices.
/// Heads are already spread over the pool, so splitting each GEMM again would only add
/// hand-offs; this calls matrixmultiply directly (with its own threading off, as
/// everywhere in the crate), which gives the same bits whatever the thread count.
#[allow(clippy::too_many_arguments)]
fn gemm_one_thread(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: &[f32],
    ta: Transpose,
    b: &[f32],
    tb: Transpose,
    c: &mut [f32],
) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    let (rsa, csa) = match ta {
        Transpose::N => (k as isize, 1),
        Transpose::T => (1, m as isize),
    };
    let (rsb, csb) = match tb {
        Transpose::N => (n as isize, 1),
        Transpose::T => (1, k as isize),
    };
    // SAFETY: the strides address exactly the lengths asserted above.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            alpha,
            a.as_ptr(),
            rsa,
            csa,
            b.as_ptr(),
            rsb,
            csb,
            0.0,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// `P̃ = P ⊙ keep/(1-p)` for head `i` (or `P` itself without dropout).
fn dropped<'a>(probs: &'a [f32], d: &Dims, i: usize, p: f32, seed: u64) -> Cow<'a, [f32]> {
    if p == 0.0 {
        return Cow::Borrowed(probs);
    }
    let n = d.tq * d.tk;
    let mut keep = vec![0u8; n];
    fill_keep_mask(&mut keep, i * n, p, seed);
    let mut out = probs.to_vec();
    super::dropout::apply(&mut out, &keep, 1.0 / (1.0 - p));
    Cow::Owned(out)
}

#[allow(clippy::too_many_arguments)]
fn fused(q: &Var, k: &Var, v: &Var, d: Dims, masks: AttentionMasks, p: f32, seed: u64) -> Var {
    assert!(
        (0.0..1.0).contains(&p),
        "attention: dropout p = {p} is not in [0, 1)"
    );
    let (qv, kv, vv) = (q.value(), k.value(), v.value());
    let Dims {
        b, h, tq, tk, dh, ..
    } = d;
    let pad: Option<Vec<bool>> = masks.key_padding.map(|m| {
        assert_eq!(
            m.len(),
            b * tk,
            "attention: key_padding_mask holds {} values, expected [B, Tk] = [{b}, {tk}]",
            m.len()
        );
        m.to_vec()
    });
    if let Some(a) = masks.additive {
        assert_eq!(
            a.shape(),
            &[tq, tk],
            "attention: additive mask shape {:?}, expected [Tq, Tk] = [{tq}, {tk}]",
            a.shape()
        );
    }
    let additive = masks.additive.map(|a| a.data().to_vec());
    let scale = 1.0 / (dh as f32).sqrt();
    let mut out = vec![0.0f32; b * h * tq * dh];
    let mut probs = vec![0.0f32; b * h * tq * tk];
    out.par_chunks_mut(tq * dh)
        .zip(probs.par_chunks_mut(tq * tk))
        .enumerate()
        .for_each(|(i, (o, pr))| {
            let (qh, kh, vh) = (
                head(qv.data(), &d, i, tq),
                head(kv.data(), &d, i, tk),
                head(vv.data(), &d, i, tk),
            );
            let mut s = vec![0.0f32; tq * tk];
            gemm_one_thread(
                tq,
                dh,
                tk,
                scale,
                &qh,
                Transpose::N,
                &kh,
                Transpose::T,
                &mut s,
            );
            if let Some(pad) = &pad {
                let row = &pad[(i / h) * tk..(i / h + 1) * tk];
                for srow in s.chunks_mut(tk) {
                    for (x, &hide) in srow.iter_mut().zip(row) {
                        if hide {
                            *x = f32::NEG_INFINITY;
                        }
                    }
                }
            }
            kernels::softmax_rows(&s, additive.as_deref(), pr, tk);
            let pd = dropped(pr, &d, i, p, seed);
            gemm_one_thread(tq, tk, dh, 1.0, &pd, Transpose::N, &vh, Transpose::N, o);
        });
    let y = to_layout(out, &d, tq);
    if !needs_grad(&[q, k, v]) {
        return Var::untracked(y);
    }
    let wants = [q.requires_grad(), k.requires_grad(), v.requires_grad()];
    Var::from_op(y, &[q, k, v], move |g| {
        let g = if d.packed {
            g.into_reshape(&[b, tq, h, dh]).permute(&[0, 2, 1, 3])
        } else {
            g
        };
        let mut dq = vec![0.0f32; b * h * tq * dh];
        let mut dk = vec![0.0f32; b * h * tk * dh];
        let mut dv = vec![0.0f32; b * h * tk * dh];
        let heads = Dims { packed: false, ..d };
        dq.par_chunks_mut(tq * dh)
            .zip(dk.par_chunks_mut(tk * dh))
            .zip(dv.par_chunks_mut(tk * dh))
            .enumerate()
            .for_each(|(i, ((dqi, dki), dvi))| {
                let (qh, kh, vh) = (
                    head(qv.data(), &d, i, tq),
                    head(kv.data(), &d, i, tk),
                    head(vv.data(), &d, i, tk),
                );
                let go = head(g.data(), &heads, i, tq);
                let pr = &probs[i * tq * tk..(i + 1) * tq * tk];
                let pd = dropped(pr, &d, i, p, seed);
                // dV = P̃ᵀ dO.
                gemm_one_thread(tk, tq, dh, 1.0, &pd, Transpose::T, &go, Transpose::N, dvi);
                // dP̃ = dO Vᵀ, then back through the dropout mask.
                let mut dp = vec![0.0f32; tq * tk];
                gemm_one_thread(
                    tq,
                    dh,
                    tk,
                    1.0,
                    &go,
                    Transpose::N,
                    &vh,
                    Transpose::T,
                    &mut dp,
                );
                if p > 0.0 {
                    let mut keep = vec![0u8; tq * tk];
                    fill_keep_mask(&mut keep, i * tq * tk, p, seed);
                    super::dropout::apply(&mut dp, &keep, 1.0 / (1.0 - p));
                }
                let mut ds = vec![0.0f32; tq * tk];
                kernels::softmax_backward_rows(pr, &dp, &mut ds, tk);
                // dQ = dS K/√dh, dK = dSᵀ Q/√dh.
                gemm_one_thread(tq, tk, dh, scale, &ds, Transpose::N, &kh, Transpose::N, dqi);
                gemm_one_thread(tk, tq, dh, scale, &ds, Transpose::T, &qh, Transpose::N, dki);
            });
        vec![
            wants[0].then(|| to_layout(dq, &d, tq)),
            wants[1].then(|| to_layout(dk, &d, tk)),
            wants[2].then(|| to_layout(dv, &d, tk)),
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
    fused(q, k, v, d, masks, p, seed)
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
    let (qs, ks) = (q.shape(), k.shape());
    assert!(
        qs.len() == 3
            && ks.len() == 3
            && qs[0] == ks[0]
            && qs[2] == ks[2]
            && heads > 0
            && qs[2] % heads == 0,
        "{op}: q shape {qs:?} and k shape {ks:?} are not [B, Tq, heads·dh] and [B, Tk, heads·dh] with {heads} heads"
    );
    let d = Dims {
        b: qs[0],
        h: heads,
        tq: qs[1],
        tk: ks[1],
        dh: qs[2] / heads,
        packed: true,
    };
    fused(q, k, v, d, masks, p, seed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck::assert_gradients;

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
}
