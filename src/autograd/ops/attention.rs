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
//! Parallelism: each batch entry is one task on the rayon pool (its block of q, k, v, the
//! output and the gradients is contiguous in both layouts); the task runs its heads' small
//! GEMMs on one thread, reading each head in place through strides, so nothing is gathered
//! or permuted and the bits do not depend on the thread count.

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

impl Dims {
    /// Within one batch entry's contiguous block (`[heads, T, dh]` or `[T, heads·dh]`), the
    /// offset of head `hi`'s first row and the stride between its rows.
    fn head(&self, hi: usize, t: usize) -> (usize, usize) {
        if self.packed {
            (hi * self.dh, self.h * self.dh)
        } else {
            (hi * t * self.dh, self.dh)
        }
    }
}

/// A row-major matrix view for [`gemm_one_thread`]: data from `off`, rows `rs` apart,
/// read as stored (`N`) or transposed (`T`).
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    off: usize,
    rs: usize,
    t: Transpose,
}

fn view(data: &[f32], (off, rs): (usize, usize), t: Transpose) -> View<'_> {
    View { data, off, rs, t }
}

/// `C = alpha·op(A)·op(B) + beta·C` on the calling thread, for one head's small matrices
/// read in place (strided) from the batch block. The heads are already spread over the
/// pool, so splitting each GEMM again would only add hand-offs; this calls matrixmultiply
/// directly (its own threading is never enabled in this crate), which gives the same bits
/// whatever the thread count.
#[allow(clippy::too_many_arguments)]
fn gemm_one_thread(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: View,
    b: View,
    beta: f32,
    c: &mut [f32],
    (c_off, c_rs): (usize, usize),
) {
    // Logical [rows, cols] operand at (off, row stride): strides of element (i, j).
    let strides = |v: &View| -> (isize, isize) {
        match v.t {
            Transpose::N => (v.rs as isize, 1),
            Transpose::T => (1, v.rs as isize),
        }
    };
    let last = |v: &View, rows: usize, cols: usize| -> usize {
        let (sr, sc) = strides(v);
        v.off + (rows.max(1) - 1) * sr as usize + (cols.max(1) - 1) * sc as usize
    };
    assert!(
        last(&a, m, k) < a.data.len()
            && last(&b, k, n) < b.data.len()
            && c_off + (m.max(1) - 1) * c_rs + n.max(1) - 1 < c.len(),
        "attention: head GEMM {m}x{k}x{n} out of bounds"
    );
    let (rsa, csa) = strides(&a);
    let (rsb, csb) = strides(&b);
    // SAFETY: the last element each operand's strides address was bounds-checked above.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            alpha,
            a.data.as_ptr().add(a.off),
            rsa,
            csa,
            b.data.as_ptr().add(b.off),
            rsb,
            csb,
            beta,
            c.as_mut_ptr().add(c_off),
            c_rs as isize,
            1,
        );
    }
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
    let (qn, kn) = (tq * h * dh, tk * h * dh);
    let pn = h * tq * tk;
    let inv_keep = 1.0 / (1.0 - p);
    // One task per batch entry: its block of every tensor is contiguous in both layouts.
    let mut out = vec![0.0f32; b * qn];
    let mut probs = vec![0.0f32; b * pn];
    out.par_chunks_mut(qn)
        .zip(probs.par_chunks_mut(pn))
        .enumerate()
        .for_each(|(bi, (o, pr))| {
            let (qb, kb, vb) = (
                &qv.data()[bi * qn..(bi + 1) * qn],
                &kv.data()[bi * kn..(bi + 1) * kn],
                &vv.data()[bi * kn..(bi + 1) * kn],
            );
            let mut s = vec![0.0f32; tq * tk];
            let mut keep = vec![0u8; if p > 0.0 { tq * tk } else { 0 }];
            for hi in 0..h {
                let (qh, kh) = (d.head(hi, tq), d.head(hi, tk));
                gemm_one_thread(
                    tq,
                    dh,
                    tk,
                    scale,
                    view(qb, qh, Transpose::N),
                    view(kb, kh, Transpose::T),
                    0.0,
                    &mut s,
                    (0, tk),
                );
                if let Some(pad) = &pad {
                    let row = &pad[bi * tk..(bi + 1) * tk];
                    for srow in s.chunks_mut(tk) {
                        for (x, &hide) in srow.iter_mut().zip(row) {
                            if hide {
                                *x = f32::NEG_INFINITY;
                            }
                        }
                    }
                }
                let ph = &mut pr[hi * tq * tk..(hi + 1) * tq * tk];
                kernels::softmax_rows(&s, additive.as_deref(), ph, tk);
                let weights: &[f32] = if p > 0.0 {
                    fill_keep_mask(&mut keep, (bi * h + hi) * tq * tk, p, seed);
                    s.copy_from_slice(ph);
                    super::dropout::apply(&mut s, &keep, inv_keep);
                    &s
                } else {
                    ph
                };
                gemm_one_thread(
                    tq,
                    tk,
                    dh,
                    1.0,
                    view(weights, (0, tk), Transpose::N),
                    view(vb, kh, Transpose::N),
                    0.0,
                    o,
                    qh,
                );
            }
        });
    let y = Tensor::from_vec(out, q.shape());
    if !needs_grad(&[q, k, v]) {
        return Var::untracked(y);
    }
    let wants = [q.requires_grad(), k.requires_grad(), v.requires_grad()];
    let (q_shape, k_shape) = (q.shape().to_vec(), k.shape().to_vec());
    Var::from_op(y, &[q, k, v], move |g| {
        let mut dq = vec![0.0f32; b * qn];
        let mut dk = vec![0.0f32; b * kn];
        let mut dv = vec![0.0f32; b * kn];
        dq.par_chunks_mut(qn)
            .zip(dk.par_chunks_mut(kn))
            .zip(dv.par_chunks_mut(kn))
            .enumerate()
            .for_each(|(bi, ((dqb, dkb), dvb))| {
                let (qb, kb, vb) = (
                    &qv.data()[bi * qn..(bi + 1) * qn],
                    &kv.data()[bi * kn..(bi + 1) * kn],
                    &vv.data()[bi * kn..(bi + 1) * kn],
                );
                let gb = &g.data()[bi * qn..(bi + 1) * qn];
                let mut pd = vec![0.0f32; tq * tk];
                let mut dp = vec![0.0f32; tq * tk];
                let mut ds = vec![0.0f32; tq * tk];
                let mut keep = vec![0u8; if p > 0.0 { tq * tk } else { 0 }];
                for hi in 0..h {
                    let (qh, kh) = (d.head(hi, tq), d.head(hi, tk));
                    let pr = &probs[(bi * h + hi) * tq * tk..(bi * h + hi + 1) * tq * tk];
                    let weights: &[f32] = if p > 0.0 {
                        fill_keep_mask(&mut keep, (bi * h + hi) * tq * tk, p, seed);
                        pd.copy_from_slice(pr);
                        super::dropout::apply(&mut pd, &keep, inv_keep);
                        &pd
                    } else {
                        pr
                    };
                    // dV = P̃ᵀ dO.
                    gemm_one_thread(
                        tk,
                        tq,
                        dh,
                        1.0,
                        view(weights, (0, tk), Transpose::T),
                        view(gb, qh, Transpose::N),
                        0.0,
                        dvb,
                        kh,
                    );
                    // dP̃ = dO Vᵀ, then back through the dropout mask.
                    gemm_one_thread(
                        tq,
                        dh,
                        tk,
                        1.0,
                        view(gb, qh, Transpose::N),
                        view(vb, kh, Transpose::T),
                        0.0,
                        &mut dp,
                        (0, tk),
                    );
                    if p > 0.0 {
                        super::dropout::apply(&mut dp, &keep, inv_keep);
                    }
                    kernels::softmax_backward_rows(pr, &dp, &mut ds, tk);
                    // dQ = dS K/√dh, dK = dSᵀ Q/√dh.
                    gemm_one_thread(
                        tq,
                        tk,
                        dh,
                        scale,
                        view(&ds, (0, tk), Transpose::N),
                        view(kb, kh, Transpose::N),
                        0.0,
                        dqb,
                        qh,
                    );
                    gemm_one_thread(
                        tk,
                        tq,
                        dh,
                        scale,
                        view(&ds, (0, tk), Transpose::T),
                        view(qb, qh, Transpose::N),
                        0.0,
                        dkb,
                        kh,
                    );
                }
            });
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
