//! The fused attention kernels: forward and backward for one batch entry per rayon task,
//! each head's small GEMMs run on that task's thread with q, k, v (and the output and
//! gradients) addressed in place through row strides, in either layout of the parent
//! module. See the parent module for the maths.

use rayon::prelude::*;

use super::super::dropout::{apply, fill_keep_mask};
use super::AttentionMasks;
use crate::tensor::gemm::Transpose;
use crate::tensor::{kernels, Tensor};

#[derive(Clone, Copy, Debug)]
pub(super) struct Dims {
    pub(super) b: usize,
    pub(super) h: usize,
    pub(super) tq: usize,
    pub(super) tk: usize,
    pub(super) dh: usize,
    pub(super) packed: bool,
}

/// Where one of q, k, v sits in its source tensor: in the packed layout, rows of `width`
/// values with this operand's `heads·dh` columns starting at `col` (so a fused
/// `[B, T, 3·E]` projection can be read in place); unused in the heads layout.
#[derive(Clone, Copy, Debug)]
pub(super) struct Operand {
    pub(super) width: usize,
    pub(super) col: usize,
}

impl Dims {
    fn e(&self) -> usize {
        self.h * self.dh
    }

    /// The operand's standard place: alone in its tensor.
    pub(super) fn alone(&self) -> Operand {
        Operand {
            width: self.e(),
            col: 0,
        }
    }

    /// Values of one batch entry's contiguous block of an operand with `t` rows.
    fn block(&self, op: Operand, t: usize) -> usize {
        if self.packed {
            t * op.width
        } else {
            self.h * t * self.dh
        }
    }

    /// Within one batch entry's block, the offset of head `hi`'s first row and the stride
    /// between its rows.
    fn head(&self, op: Operand, hi: usize, t: usize) -> (usize, usize) {
        if self.packed {
            (op.col + hi * self.dh, op.width)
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

/// The validated masks, owned so the backward closure can keep them.
pub(super) struct Masks {
    pad: Option<Vec<bool>>,
    additive: Option<Vec<f32>>,
}

pub(super) fn check_masks(d: &Dims, masks: AttentionMasks) -> Masks {
    let (b, tq, tk) = (d.b, d.tq, d.tk);
    let pad = masks.key_padding.map(|m| {
        assert_eq!(
            m.len(),
            b * tk,
            "attention: key_padding_mask holds {} values, expected [B, Tk] = [{b}, {tk}]",
            m.len()
        );
        m.to_vec()
    });
    let additive = masks.additive.map(|a| {
        assert_eq!(
            a.shape(),
            &[tq, tk],
            "attention: additive mask shape {:?}, expected [Tq, Tk] = [{tq}, {tk}]",
            a.shape()
        );
        a.data().to_vec()
    });
    Masks { pad, additive }
}

/// The forward pass: the output in the standard layout (`[B, heads, Tq, dh]` or
/// `[B, Tq, E]`) and the attention weights `P` `[B, heads, Tq, Tk]`.
#[allow(clippy::too_many_arguments)]
pub(super) fn forward_core(
    src: [&Tensor; 3],
    ops: [Operand; 3],
    d: &Dims,
    masks: &Masks,
    p: f32,
    seed: u64,
) -> (Vec<f32>, Vec<f32>) {
    assert!(
        (0.0..1.0).contains(&p),
        "attention: dropout p = {p} is not in [0, 1)"
    );
    let Dims {
        b, h, tq, tk, dh, ..
    } = *d;
    let scale = 1.0 / (dh as f32).sqrt();
    let out_op = d.alone();
    let (qn, kn, vn, on) = (
        d.block(ops[0], tq),
        d.block(ops[1], tk),
        d.block(ops[2], tk),
        d.block(out_op, tq),
    );
    let pn = h * tq * tk;
    let inv_keep = 1.0 / (1.0 - p);
    // One task per batch entry: its block of every tensor is contiguous in both layouts.
    let mut out = vec![0.0f32; b * on];
    let mut probs = vec![0.0f32; b * pn];
    out.par_chunks_mut(on)
        .zip(probs.par_chunks_mut(pn))
        .enumerate()
        .for_each(|(bi, (o, pr))| {
            let (qb, kb, vb) = (
                &src[0].data()[bi * qn..(bi + 1) * qn],
                &src[1].data()[bi * kn..(bi + 1) * kn],
                &src[2].data()[bi * vn..(bi + 1) * vn],
            );
            let mut s = vec![0.0f32; tq * tk];
            let mut keep = vec![0u8; if p > 0.0 { tq * tk } else { 0 }];
            for hi in 0..h {
                let (qh, kh, vh) = (
                    d.head(ops[0], hi, tq),
                    d.head(ops[1], hi, tk),
                    d.head(ops[2], hi, tk),
                );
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
                if let Some(pad) = &masks.pad {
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
                kernels::softmax_rows(&s, masks.additive.as_deref(), ph, tk);
                let weights: &[f32] = if p > 0.0 {
                    fill_keep_mask(&mut keep, (bi * h + hi) * tq * tk, p, seed);
                    s.copy_from_slice(ph);
                    apply(&mut s, &keep, inv_keep);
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
                    view(vb, vh, Transpose::N),
                    0.0,
                    o,
                    d.head(out_op, hi, tq),
                );
            }
        });
    (out, probs)
}

/// The backward pass from `g` (the output's gradient, standard layout). The gradient of
/// operand `X` (q, k, v) has the layout of the tensor it was read from and is written into
/// buffer `sinks[X]` at the place `ops[X]` describes, so operands read from one fused
/// tensor get one fused gradient with no copy. Returns the buffers, `B` blocks each.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward_core(
    src: [&Tensor; 3],
    ops: [Operand; 3],
    sinks: [usize; 3],
    d: &Dims,
    probs: &[f32],
    g: &Tensor,
    p: f32,
    seed: u64,
) -> Vec<Vec<f32>> {
    let Dims {
        b, h, tq, tk, dh, ..
    } = *d;
    let scale = 1.0 / (dh as f32).sqrt();
    let std_op = d.alone();
    let blocks = [
        d.block(ops[0], tq),
        d.block(ops[1], tk),
        d.block(ops[2], tk),
    ];
    let sq = d.block(std_op, tq);
    let inv_keep = 1.0 / (1.0 - p);
    let n_bufs = sinks.iter().max().map_or(0, |m| m + 1);
    let mut bufs: Vec<Vec<f32>> = (0..n_bufs)
        .map(|i| {
            let x = sinks.iter().position(|&s| s == i).expect("sinks are 0..n");
            vec![0.0f32; b * blocks[x]]
        })
        .collect();
    // Hand each task its batch entry's block of every buffer.
    let mut per_batch: Vec<Vec<&mut [f32]>> = (0..b).map(|_| Vec::new()).collect();
    for (i, buf) in bufs.iter_mut().enumerate() {
        let x = sinks.iter().position(|&s| s == i).expect("sinks are 0..n");
        for (bi, chunk) in buf.chunks_mut(blocks[x]).enumerate() {
            per_batch[bi].push(chunk);
        }
    }
    per_batch
        .into_par_iter()
        .enumerate()
        .for_each(|(bi, mut out)| {
            let (qb, kb, vb) = (
                &src[0].data()[bi * blocks[0]..(bi + 1) * blocks[0]],
                &src[1].data()[bi * blocks[1]..(bi + 1) * blocks[1]],
                &src[2].data()[bi * blocks[2]..(bi + 1) * blocks[2]],
            );
            let gb = &g.data()[bi * sq..(bi + 1) * sq];
            let mut pd = vec![0.0f32; tq * tk];
            let mut dp = vec![0.0f32; tq * tk];
            let mut ds = vec![0.0f32; tq * tk];
            let mut keep = vec![0u8; if p > 0.0 { tq * tk } else { 0 }];
            for hi in 0..h {
                let (qh, kh, vh) = (
                    d.head(ops[0], hi, tq),
                    d.head(ops[1], hi, tk),
                    d.head(ops[2], hi, tk),
                );
                let gq = d.head(std_op, hi, tq);
                let pr = &probs[(bi * h + hi) * tq * tk..(bi * h + hi + 1) * tq * tk];
                let weights: &[f32] = if p > 0.0 {
                    fill_keep_mask(&mut keep, (bi * h + hi) * tq * tk, p, seed);
                    pd.copy_from_slice(pr);
                    apply(&mut pd, &keep, inv_keep);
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
                    view(gb, gq, Transpose::N),
                    0.0,
                    out[sinks[2]],
                    vh,
                );
                // dP̃ = dO Vᵀ, then back through the dropout mask.
                gemm_one_thread(
                    tq,
                    dh,
                    tk,
                    1.0,
                    view(gb, gq, Transpose::N),
                    view(vb, vh, Transpose::T),
                    0.0,
                    &mut dp,
                    (0, tk),
                );
                if p > 0.0 {
                    apply(&mut dp, &keep, inv_keep);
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
                    out[sinks[0]],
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
                    out[sinks[1]],
                    kh,
                );
            }
        });
    bufs
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::gemm::gemm_naive;

    /// The strided one-thread GEMM against the naive reference, with operands read from
    /// the middle of wider rows (as heads are) and every transpose.
    #[test]
    fn strided_head_gemm_matches_naive() {
        let (m, k, n) = (5, 7, 3);
        let (w, off) = (20, 4);
        let a_wide = Tensor::randn(&[m.max(k), w], 1);
        let b_wide = Tensor::randn(&[k.max(n), w], 2);
        for ta in [Transpose::N, Transpose::T] {
            for tb in [Transpose::N, Transpose::T] {
                // Contiguous copies of the logical operands' storage for the reference.
                let (ar, ac) = if ta == Transpose::N { (m, k) } else { (k, m) };
                let (br, bc) = if tb == Transpose::N { (k, n) } else { (n, k) };
                let a: Vec<f32> = (0..ar)
                    .flat_map(|r| a_wide.data()[r * w + off..r * w + off + ac].to_vec())
                    .collect();
                let b: Vec<f32> = (0..br)
                    .flat_map(|r| b_wide.data()[r * w + off..r * w + off + bc].to_vec())
                    .collect();
                let mut want = vec![0.0f32; m * n];
                gemm_naive(m, k, n, &a, ta, &b, tb, &mut want, false);
                let mut got = vec![7.0f32; 2 * m * n + 3];
                gemm_one_thread(
                    m,
                    k,
                    n,
                    0.5,
                    view(a_wide.data(), (off, w), ta),
                    view(b_wide.data(), (off, w), tb),
                    0.0,
                    &mut got,
                    (3, 2 * n),
                );
                for i in 0..m {
                    for j in 0..n {
                        let (x, y) = (got[3 + i * 2 * n + j], 0.5 * want[i * n + j]);
                        assert!((x - y).abs() < 1e-5, "{ta:?}{tb:?} ({i},{j}): {x} vs {y}");
                    }
                    // Columns between the rows of C are left alone.
                    assert_eq!(got[3 + i * 2 * n + n], 7.0);
                }
            }
        }
    }
}
