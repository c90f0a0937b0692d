//! The textbook MiniLM forward pass that [`MiniLm::forward`] is tested against.
//!
//! It differs from the fast path in every place a bug could hide: sequences are padded to
//! `[B, Lmax]` instead of packed, attention covers all Lmax keys with an additive key-padding
//! mask (`-inf` at padding, the way PyTorch batches BERT), heads are sliced out of Q, K and V
//! by index instead of rearranged, and every matrix product is a plain loop summed in `f64`.
//! LayerNorm, softmax and GELU are the `tensor::kernels` row kernels, tested on their own
//! against their `f64` references.

use super::minilm::{add_into, BatchOutput, MiniLm};
use crate::tensor::kernels::{gelu_erf_slice, layer_norm_rows, softmax_rows};

impl MiniLm {
    /// Reference forward: the textbook computation on a padded batch, for testing
    /// [`MiniLm::forward`] against.
    ///
    /// Sequences are padded with `[PAD]` (id 0) to `[B, Lmax]`; every matrix product is a
    /// plain loop summed in `f64`; attention runs over all Lmax keys with an additive
    /// key-padding mask (`-inf` at padding), the way PyTorch batches BERT. Padded rows are
    /// computed and then dropped. Slow: for tests on small models and short batches.
    pub fn forward_reference(&self, seqs: &[&[u32]]) -> BatchOutput {
        self.check_input(seqs);
        let cfg = &self.cfg;
        let (d, f, nh, dh) = (cfg.hidden, cfg.intermediate, cfg.heads, cfg.head_dim());
        let b = seqs.len();
        let lmax = seqs.iter().map(|s| s.len()).max().unwrap_or(0);
        let rows = b * lmax;
        let mut x = vec![0.0f32; rows * d];
        for s in 0..b {
            for t in 0..lmax {
                let id = seqs[s].get(t).copied().unwrap_or(0) as usize;
                for j in 0..d {
                    x[(s * lmax + t) * d + j] =
                        self.word[id * d + j] + self.pos[t * d + j] + self.typ[j];
                }
            }
        }
        let ln = |x: &[f32], g: &[f32], bb: &[f32]| {
            let mut out = vec![0.0f32; x.len()];
            let n = x.len() / d;
            let (mut m, mut r) = (vec![0.0; n], vec![0.0; n]);
            layer_norm_rows(x, Some(g), Some(bb), cfg.eps, &mut out, &mut m, &mut r, d);
            out
        };
        x = ln(&x, &self.emb_ln_g, &self.emb_ln_b);
        // mask[s][j] = 0 for a real key, -inf for padding.
        let mask: Vec<f32> = (0..rows)
            .map(|i| {
                if i % lmax.max(1) < seqs[i / lmax.max(1)].len() {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
            .collect();
        for layer in &self.layers {
            let qkv = naive_linear(&x, &layer.qkv_w, &layer.qkv_b, d, 3 * d);
            let mut ctx = vec![0.0f32; rows * d];
            let mut scores = vec![0.0f32; lmax];
            let mut probs = vec![0.0f32; lmax];
            for s in 0..b {
                for h in 0..nh {
                    for i in 0..lmax {
                        let q = &qkv[(s * lmax + i) * 3 * d + h * dh..][..dh];
                        for (j, sc) in scores.iter_mut().enumerate() {
                            let k = &qkv[(s * lmax + j) * 3 * d + d + h * dh..][..dh];
                            let dot: f64 =
                                q.iter().zip(k).map(|(a, c)| *a as f64 * *c as f64).sum();
                            *sc = (dot / (dh as f64).sqrt()) as f32;
                        }
                        softmax_rows(
                            &scores,
                            Some(&mask[s * lmax..(s + 1) * lmax]),
                            &mut probs,
                            lmax,
                        );
                        for e in 0..dh {
                            let mut acc = 0.0f64;
                            for (j, p) in probs.iter().enumerate() {
                                acc += *p as f64
                                    * qkv[(s * lmax + j) * 3 * d + 2 * d + h * dh + e] as f64;
                            }
                            ctx[(s * lmax + i) * d + h * dh + e] = acc as f32;
                        }
                    }
                }
            }
            let mut y = naive_linear(&ctx, &layer.out_w, &layer.out_b, d, d);
            add_into(&mut y, &x);
            x = ln(&y, &layer.ln1_g, &layer.ln1_b);
            let h1 = naive_linear(&x, &layer.ff_in_w, &layer.ff_in_b, d, f);
            let mut h2 = vec![0.0f32; h1.len()];
            gelu_erf_slice(&h1, &mut h2);
            let mut y = naive_linear(&h2, &layer.ff_out_w, &layer.ff_out_b, f, d);
            add_into(&mut y, &x);
            x = ln(&y, &layer.ln2_g, &layer.ln2_b);
        }
        let mut packed = Vec::new();
        let mut offsets = vec![0];
        for (s, ids) in seqs.iter().enumerate() {
            packed.extend_from_slice(&x[s * lmax * d..(s * lmax + ids.len()) * d]);
            offsets.push(offsets[s] + ids.len());
        }
        BatchOutput::new(packed, offsets, d)
    }
}

/// `x[R, K] · W + b` with `W` stored `[K, N]`, as a plain triple loop summed in `f64`.
fn naive_linear(x: &[f32], w: &[f32], b: &[f32], k: usize, n: usize) -> Vec<f32> {
    let rows = x.len() / k;
    let mut y = vec![0.0f32; rows * n];
    for i in 0..rows {
        for j in 0..n {
            let mut acc = b[j] as f64;
            for p in 0..k {
                acc += x[i * k + p] as f64 * w[p * n + j] as f64;
            }
            y[i * n + j] = acc as f32;
        }
    }
    y
}
