//! The MiniLM sentence encoder (all-MiniLM-L6-v2): a 6-layer post-LN BERT, inference only.
//!
//! Shapes: B sequences, sequence `s` has L_s tokens, R = Σ L_s rows in all, D = 384 hidden
//! width, F = 1536 feed-forward width, NH = 12 heads of width DH = 32.
//!
//! The forward pass, for every row (token) `r` at position `t` of its sequence:
//! - embeddings: `x = LN(word[id] + pos[t] + type[0])`;
//! - each layer: `q, k, v = x·Wqᵀ+bq, x·Wkᵀ+bk, x·Wvᵀ+bv`; per head
//!   `ctx = softmax(q·kᵀ/√DH)·v` over the tokens of the same sequence;
//!   `x = LN(x + ctx·Woᵀ + bo)`; `x = LN(x + GELU(x·W1ᵀ + b1)·W2ᵀ + b2)` (GELU with erf);
//! - the sentence embedding: mean of the final `x` over all L_s tokens of a sequence
//!   (`[CLS]` and `[SEP]` included), divided by `max(‖mean‖, 1e-12)`.
//!
//! Batching: the rows of all sequences are packed one after another with no padding, so the
//! GEMMs never spend work on padding and attention for a sequence reads only its own keys.
//! That is the same computation as a padded `[B, Lmax]` batch with a key-padding mask (which
//! [`MiniLm::forward_reference`] in [`super::reference`] runs, as the independent check), minus the wasted work;
//! [`BatchOutput::padded`] returns the padded form and its mask for consumers that want it.
//!
//! Weights are stored by PyTorch as `[out, in]`; they are transposed once at load time to
//! `[in, out]` so every GEMM runs `x · W` with both operands untransposed. matrixmultiply packs
//! either layout, but the untransposed one packs faster: on this machine a 20-row
//! `[20, 384] · [384, 1152]` product took 0.73 ms against 0.92 ms with `Transpose::T` (same
//! bits either way, as packing does not change the summation order). Q, K and V are
//! concatenated into one `[D, 3D]` matrix so each layer starts with one GEMM, and each bias is
//! written into the output before the GEMM accumulates onto it, together with the residual
//! where one follows, which saves two passes over the activations per sub-layer.

use rayon::prelude::*;

use super::TextError;
use crate::tensor::gemm::{gemm, Transpose};
use crate::tensor::kernels::{for_each_row, gelu_erf_slice, layer_norm_rows, softmax_rows};
use crate::tensor::Tensor;

/// Sizes of a BERT encoder.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MiniLmConfig {
    /// Vocabulary entries (rows of the word embedding).
    pub vocab_size: usize,
    /// Hidden width D.
    pub hidden: usize,
    /// Encoder layers.
    pub layers: usize,
    /// Attention heads NH (D must be a multiple).
    pub heads: usize,
    /// Feed-forward width F.
    pub intermediate: usize,
    /// Learned absolute positions (the longest sequence).
    pub max_positions: usize,
    /// Token types (only type 0 is used).
    pub type_vocab: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
}

impl MiniLmConfig {
    /// all-MiniLM-L6-v2 (its `config.json`).
    pub const ALL_MINILM_L6_V2: MiniLmConfig = MiniLmConfig {
        vocab_size: 30522,
        hidden: 384,
        layers: 6,
        heads: 12,
        intermediate: 1536,
        max_positions: 512,
        type_vocab: 2,
        eps: 1e-12,
    };

    /// Width of one head, DH = D / NH.
    pub fn head_dim(&self) -> usize {
        self.hidden / self.heads
    }
}

/// One post-LN encoder layer's weights; matrices are `[in, out]`.
pub(super) struct Layer {
    /// `[D, 3D]`: columns 0..D are Wq, D..2D Wk, 2D..3D Wv.
    pub(super) qkv_w: Vec<f32>,
    pub(super) qkv_b: Vec<f32>,
    pub(super) out_w: Vec<f32>,
    pub(super) out_b: Vec<f32>,
    pub(super) ln1_g: Vec<f32>,
    pub(super) ln1_b: Vec<f32>,
    pub(super) ff_in_w: Vec<f32>,
    pub(super) ff_in_b: Vec<f32>,
    pub(super) ff_out_w: Vec<f32>,
    pub(super) ff_out_b: Vec<f32>,
    pub(super) ln2_g: Vec<f32>,
    pub(super) ln2_b: Vec<f32>,
}

/// The frozen encoder.
pub struct MiniLm {
    pub(super) cfg: MiniLmConfig,
    pub(super) word: Vec<f32>,
    pub(super) pos: Vec<f32>,
    pub(super) typ: Vec<f32>,
    pub(super) emb_ln_g: Vec<f32>,
    pub(super) emb_ln_b: Vec<f32>,
    pub(super) layers: Vec<Layer>,
}

/// Reads F32 tensors by name from a safetensors file, checking every shape.
struct Loader<'a> {
    st: safetensors::SafeTensors<'a>,
    origin: &'a str,
}

impl Loader<'_> {
    fn get(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, TextError> {
        let t = self.st.tensor(name).map_err(|_| {
            TextError::Weights(format!(
                "{}: tensor `{name}` (F32 {shape:?}) is missing; this is not all-MiniLM-L6-v2's \
                 model.safetensors, or the file is damaged",
                self.origin
            ))
        })?;
        if t.dtype() != safetensors::Dtype::F32 {
            return Err(TextError::Weights(format!(
                "{}: tensor `{name}` is {:?}, expected F32",
                self.origin,
                t.dtype()
            )));
        }
        if t.shape() != shape {
            return Err(TextError::Weights(format!(
                "{}: tensor `{name}` has shape {:?}, expected {shape:?}",
                self.origin,
                t.shape()
            )));
        }
        Ok(t.data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

impl MiniLm {
    /// Loads all-MiniLM-L6-v2 from the bytes of its `model.safetensors`; `origin` names the
    /// file in errors.
    pub fn from_safetensors(bytes: &[u8], origin: &str) -> Result<MiniLm, TextError> {
        MiniLm::from_safetensors_with(bytes, origin, MiniLmConfig::ALL_MINILM_L6_V2)
    }

    /// Loads a BERT encoder of the given sizes (the tests use small random ones). Tensors are
    /// found by their PyTorch names; a missing tensor or a wrong shape or dtype is an error
    /// naming it. `embeddings.position_ids` and `pooler.*` are not used.
    pub fn from_safetensors_with(
        bytes: &[u8],
        origin: &str,
        cfg: MiniLmConfig,
    ) -> Result<MiniLm, TextError> {
        assert!(
            cfg.heads > 0 && cfg.hidden.is_multiple_of(cfg.heads),
            "MiniLmConfig: hidden {} is not a multiple of heads {}",
            cfg.hidden,
            cfg.heads
        );
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| {
            TextError::Format(format!("{origin}: not a readable safetensors file: {e}"))
        })?;
        let l = Loader { st, origin };
        let (d, f) = (cfg.hidden, cfg.intermediate);
        let mut layers = Vec::with_capacity(cfg.layers);
        for i in 0..cfg.layers {
            let p = format!("encoder.layer.{i}.");
            let g = |n: &str, shape: &[usize]| l.get(&format!("{p}{n}"), shape);
            let mut qkv_w = g("attention.self.query.weight", &[d, d])?;
            qkv_w.extend(g("attention.self.key.weight", &[d, d])?);
            qkv_w.extend(g("attention.self.value.weight", &[d, d])?);
            let mut qkv_b = g("attention.self.query.bias", &[d])?;
            qkv_b.extend(g("attention.self.key.bias", &[d])?);
            qkv_b.extend(g("attention.self.value.bias", &[d])?);
            layers.push(Layer {
                qkv_w: to_in_out(&qkv_w, 3 * d, d),
                qkv_b,
                out_w: to_in_out(&g("attention.output.dense.weight", &[d, d])?, d, d),
                out_b: g("attention.output.dense.bias", &[d])?,
                ln1_g: g("attention.output.LayerNorm.weight", &[d])?,
                ln1_b: g("attention.output.LayerNorm.bias", &[d])?,
                ff_in_w: to_in_out(&g("intermediate.dense.weight", &[f, d])?, f, d),
                ff_in_b: g("intermediate.dense.bias", &[f])?,
                ff_out_w: to_in_out(&g("output.dense.weight", &[d, f])?, d, f),
                ff_out_b: g("output.dense.bias", &[d])?,
                ln2_g: g("output.LayerNorm.weight", &[d])?,
                ln2_b: g("output.LayerNorm.bias", &[d])?,
            });
        }
        Ok(MiniLm {
            word: l.get("embeddings.word_embeddings.weight", &[cfg.vocab_size, d])?,
            pos: l.get(
                "embeddings.position_embeddings.weight",
                &[cfg.max_positions, d],
            )?,
            typ: l.get(
                "embeddings.token_type_embeddings.weight",
                &[cfg.type_vocab, d],
            )?,
            emb_ln_g: l.get("embeddings.LayerNorm.weight", &[d])?,
            emb_ln_b: l.get("embeddings.LayerNorm.bias", &[d])?,
            layers,
            cfg,
        })
    }

    /// The sizes.
    pub fn config(&self) -> &MiniLmConfig {
        &self.cfg
    }

    /// Checks ids and lengths; out-of-range ids are a caller bug (the tokenizer never makes them).
    pub(super) fn check_input(&self, seqs: &[&[u32]]) {
        for (s, ids) in seqs.iter().enumerate() {
            assert!(
                ids.len() <= self.cfg.max_positions,
                "MiniLm::forward: sequence {s} has {} tokens, the model has {} positions",
                ids.len(),
                self.cfg.max_positions
            );
            if let Some(&bad) = ids.iter().find(|&&id| id as usize >= self.cfg.vocab_size) {
                panic!(
                    "MiniLm::forward: sequence {s} has token id {bad}, vocabulary is {}",
                    self.cfg.vocab_size
                );
            }
        }
    }

    /// The embedding layer: `out[r] = LN(word[id] + pos[t] + type[0])` for every packed row,
    /// using `sum` (`[R, D]`) as scratch.
    fn embed_into(&self, seqs: &[&[u32]], offsets: &[usize], sum: &mut [f32], out: &mut [f32]) {
        let d = self.cfg.hidden;
        // (id, position) of every packed row.
        let mut rows = Vec::with_capacity(offsets[seqs.len()]);
        for (s, ids) in seqs.iter().enumerate() {
            debug_assert_eq!(rows.len(), offsets[s]);
            rows.extend(ids.iter().enumerate().map(|(t, &id)| (id as usize, t)));
        }
        for_each_row(sum, d, |r, row| {
            let (id, t) = rows[r];
            let (w, p) = (&self.word[id * d..][..d], &self.pos[t * d..][..d]);
            for (j, v) in row.iter_mut().enumerate() {
                *v = w[j] + p[j] + self.typ[j];
            }
        });
        let rows = out.len() / d;
        let (mut mean, mut rstd) = (vec![0.0f32; rows], vec![0.0f32; rows]);
        let (g, b) = (Some(&self.emb_ln_g[..]), Some(&self.emb_ln_b[..]));
        layer_norm_rows(sum, g, b, self.cfg.eps, out, &mut mean, &mut rstd, d);
    }

    /// Output of the embedding layer (before the first encoder layer) for one sequence,
    /// `[L, D]`; exposed so parity tests can localise a mismatch.
    pub fn embeddings(&self, ids: &[u32]) -> Tensor {
        self.check_input(&[ids]);
        let d = self.cfg.hidden;
        let (mut sum, mut out) = (vec![0.0f32; ids.len() * d], vec![0.0f32; ids.len() * d]);
        self.embed_into(&[ids], &[0, ids.len()], &mut sum, &mut out);
        Tensor::from_vec(out, &[ids.len(), d])
    }

    /// Encodes a batch of token-id sequences (each `[CLS] … [SEP]`, any lengths ≤ 512).
    pub fn forward(&self, seqs: &[&[u32]]) -> BatchOutput {
        self.check_input(seqs);
        let cfg = &self.cfg;
        let (d, f, nh, dh) = (cfg.hidden, cfg.intermediate, cfg.heads, cfg.head_dim());
        let mut offsets = vec![0usize];
        for s in seqs {
            offsets.push(offsets.last().copied().unwrap_or(0) + s.len());
        }
        let r = offsets[seqs.len()];
        // All activations live in these buffers, allocated once per call.
        let mut x = vec![0.0f32; r * d];
        let mut tmp = vec![0.0f32; r * d];
        let mut qkv = vec![0.0f32; r * 3 * d];
        let mut heads = vec![0.0f32; r * 3 * d];
        let mut ctx_h = vec![0.0f32; r * d];
        let mut ctx = vec![0.0f32; r * d];
        let mut ff = vec![0.0f32; r * f];
        let mut ff_act = vec![0.0f32; r * f];
        let (mut mean, mut rstd) = (vec![0.0f32; r], vec![0.0f32; r]);

        self.embed_into(seqs, &offsets, &mut tmp, &mut x);

        let scale = 1.0 / (dh as f32).sqrt();
        for layer in &self.layers {
            linear(&x, &layer.qkv_w, &layer.qkv_b, None, &mut qkv, d, 3 * d);
            split_heads(&qkv, &mut heads, r, nh, dh, scale);
            attention(&heads, &mut ctx_h, &offsets, nh, dh);
            merge_heads(&ctx_h, &mut ctx, r, nh, dh);
            linear(&ctx, &layer.out_w, &layer.out_b, Some(&x), &mut tmp, d, d);
            let (g, b) = (Some(&layer.ln1_g[..]), Some(&layer.ln1_b[..]));
            layer_norm_rows(&tmp, g, b, cfg.eps, &mut x, &mut mean, &mut rstd, d);
            linear(&x, &layer.ff_in_w, &layer.ff_in_b, None, &mut ff, d, f);
            gelu_erf_slice(&ff, &mut ff_act);
            linear(
                &ff_act,
                &layer.ff_out_w,
                &layer.ff_out_b,
                Some(&x),
                &mut tmp,
                f,
                d,
            );
            let (g, b) = (Some(&layer.ln2_g[..]), Some(&layer.ln2_b[..]));
            layer_norm_rows(&tmp, g, b, cfg.eps, &mut x, &mut mean, &mut rstd, d);
        }
        BatchOutput::new(x, offsets, d)
    }
}

/// PyTorch's `[out, in]` matrix `w` rewritten as `[in, out]`.
fn to_in_out(w: &[f32], out: usize, inp: usize) -> Vec<f32> {
    let mut t = vec![0.0f32; w.len()];
    for o in 0..out {
        for i in 0..inp {
            t[i * out + o] = w[o * inp + i];
        }
    }
    t
}

/// `y[R, N] = x[R, K] · W + b (+ residual)` with `W` stored `[K, N]`: each row of `y` starts
/// as the bias (plus the residual row, `[R, N]`, when given) and the GEMM accumulates onto it.
fn linear(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    residual: Option<&[f32]>,
    y: &mut [f32],
    k: usize,
    n: usize,
) {
    let rows = x.len() / k;
    for_each_row(y, n, |r, row| match residual {
        Some(res) => {
            for ((o, &bv), &rv) in row.iter_mut().zip(b).zip(&res[r * n..(r + 1) * n]) {
                *o = bv + rv;
            }
        }
        None => row.copy_from_slice(b),
    });
    gemm(rows, k, n, x, Transpose::N, w, Transpose::N, y, true);
}

/// `acc += x`, elementwise (the residual connections).
pub(super) fn add_into(acc: &mut [f32], x: &[f32]) {
    for (a, v) in acc.iter_mut().zip(x) {
        *a += v;
    }
}

/// `[R, 3·NH·DH]` (Q | K | V, heads side by side) to `[3, NH, R, DH]`, so that every head's
/// rows of one sequence are contiguous. Q is multiplied by `scale` = 1/√DH on the way.
fn split_heads(qkv: &[f32], heads: &mut [f32], r: usize, nh: usize, dh: usize, scale: f32) {
    let d = nh * dh;
    if r == 0 {
        return;
    }
    // One "row" of the output is the whole [R, DH] block of one (part, head).
    for_each_row(heads, r * dh, |blk, block| {
        let (part, h) = (blk / nh, blk % nh);
        let mul = if part == 0 { scale } else { 1.0 };
        for (row, to) in block.chunks_mut(dh).enumerate() {
            let from = &qkv[row * 3 * d + part * d + h * dh..][..dh];
            for (o, v) in to.iter_mut().zip(from) {
                *o = v * mul;
            }
        }
    });
}

/// `[NH, R, DH]` back to `[R, NH·DH]`.
fn merge_heads(ctx_h: &[f32], ctx: &mut [f32], r: usize, nh: usize, dh: usize) {
    for_each_row(ctx, nh * dh, |row, dst| {
        for h in 0..nh {
            dst[h * dh..(h + 1) * dh].copy_from_slice(&ctx_h[(h * r + row) * dh..][..dh]);
        }
    });
}

/// Scaled dot-product attention for every (head, sequence) pair, in parallel.
///
/// `heads` is `[3, NH, R, DH]` with Q already scaled; `ctx_h` (`[NH, R, DH]`) receives
/// `softmax(Q·Kᵀ)·V` for each head, each sequence attending only to its own rows
/// `offsets[s]..offsets[s+1]`. Each task owns one contiguous `[L_s, DH]` block of `ctx_h`.
fn attention(heads: &[f32], ctx_h: &mut [f32], offsets: &[usize], nh: usize, dh: usize) {
    let r = *offsets.last().unwrap_or(&0);
    let b = offsets.len() - 1;
    // Cut ctx_h into its (head, sequence) blocks, head-major, sequence-minor.
    let mut blocks: Vec<(usize, usize, &mut [f32])> = Vec::with_capacity(nh * b);
    let mut rest = ctx_h;
    for h in 0..nh {
        for s in 0..b {
            let (blk, tail) = rest.split_at_mut((offsets[s + 1] - offsets[s]) * dh);
            blocks.push((h, s, blk));
            rest = tail;
        }
    }
    let part = |p: usize, h: usize, s: usize| &heads[((p * nh + h) * r + offsets[s]) * dh..];
    blocks.into_par_iter().for_each_init(
        || (Vec::new(), Vec::new()),
        |(scores, probs): &mut (Vec<f32>, Vec<f32>), (h, s, out)| {
            let l = offsets[s + 1] - offsets[s];
            if l == 0 {
                return;
            }
            scores.resize(l * l, 0.0);
            probs.resize(l * l, 0.0);
            let (q, k, v) = (
                &part(0, h, s)[..l * dh],
                &part(1, h, s)[..l * dh],
                &part(2, h, s)[..l * dh],
            );
            gemm(l, dh, l, q, Transpose::N, k, Transpose::T, scores, false);
            softmax_rows(scores, None, probs, l);
            gemm(l, l, dh, probs, Transpose::N, v, Transpose::N, out, false);
        },
    );
}

/// Final hidden states of a packed batch and the sentence embeddings.
#[derive(Clone, Debug)]
pub struct BatchOutput {
    hidden: Vec<f32>,
    offsets: Vec<usize>,
    sentences: Vec<f32>,
    d: usize,
}

impl BatchOutput {
    /// Packs the final states `hidden` (`[R, D]`, sequences back to back at `offsets`) and
    /// computes each sequence's mean-pooled, L2-normalised embedding.
    pub(super) fn new(hidden: Vec<f32>, offsets: Vec<usize>, d: usize) -> BatchOutput {
        let b = offsets.len() - 1;
        let mut sentences = vec![0.0f32; b * d];
        for s in 0..b {
            let rows = &hidden[offsets[s] * d..offsets[s + 1] * d];
            let n = (offsets[s + 1] - offsets[s]).max(1) as f64;
            let mut acc = vec![0.0f64; d];
            for row in rows.chunks(d) {
                for (a, &v) in acc.iter_mut().zip(row) {
                    *a += v as f64;
                }
            }
            let norm = acc.iter().map(|a| (a / n) * (a / n)).sum::<f64>().sqrt();
            let denom = norm.max(1e-12);
            for (o, a) in sentences[s * d..(s + 1) * d].iter_mut().zip(&acc) {
                *o = (a / n / denom) as f32;
            }
        }
        BatchOutput {
            hidden,
            offsets,
            sentences,
            d,
        }
    }

    /// Number of sequences B.
    pub fn len(&self) -> usize {
        self.offsets.len() - 1
    }

    /// True for an empty batch.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Tokens in sequence `i`.
    pub fn seq_len(&self, i: usize) -> usize {
        self.offsets[i + 1] - self.offsets[i]
    }

    /// Final hidden states of sequence `i`, `[L_i, D]`.
    pub fn token_states(&self, i: usize) -> Tensor {
        let (a, b) = (self.offsets[i] * self.d, self.offsets[i + 1] * self.d);
        Tensor::from_slice(&self.hidden[a..b], &[self.seq_len(i), self.d])
    }

    /// Sentence embedding of sequence `i`, `[D]`, unit length.
    pub fn sentence(&self, i: usize) -> Tensor {
        Tensor::from_slice(&self.sentences[i * self.d..(i + 1) * self.d], &[self.d])
    }

    /// All sentence embeddings, `[B, D]`.
    pub fn sentences(&self) -> Tensor {
        Tensor::from_slice(&self.sentences, &[self.len(), self.d])
    }

    /// The padded form: states `[B, Lmax, D]` (zeros at padding) and the key-padding mask
    /// `[B, Lmax]`, `true` where a position is padding (PyTorch's convention).
    pub fn padded(&self) -> (Tensor, Vec<bool>) {
        let (b, d) = (self.len(), self.d);
        let lmax = (0..b).map(|i| self.seq_len(i)).max().unwrap_or(0);
        let mut states = vec![0.0f32; b * lmax * d];
        let mut mask = vec![true; b * lmax];
        for i in 0..b {
            let l = self.seq_len(i);
            states[i * lmax * d..][..l * d]
                .copy_from_slice(&self.hidden[self.offsets[i] * d..self.offsets[i + 1] * d]);
            mask[i * lmax..i * lmax + l].fill(false);
        }
        (Tensor::from_vec(states, &[b, lmax, d]), mask)
    }
}
