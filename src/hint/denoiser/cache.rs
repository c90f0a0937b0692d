//! The per-window cache of the denoiser for generation: everything a pass computes from
//! the window's conditions alone, kept across the S diffusion steps of that window, and
//! the cached pass itself ([`Denoiser::forward_cached`]).
//!
//! Of a `paper` block's weights, the partner and text key/value projections are 4·d² and
//! the four AdaLN modulations 12·d², out of 28·d²: with the memories' keys/values kept
//! and every step's modulation computed once per window, each step reads 12·d² per block
//! instead of 28·d², and the modulation weights are read once per window instead of S
//! times. The AdaLN condition depends on (t, window index, T_N) only, which every person
//! and both guidance branches share, so the modulations of all S·B rows come from the S
//! distinct rows (S·B = 40 for 2 persons with guidance, S = 10). The history tokens'
//! projection is kept too.
//!
//! The cached pass also skips work whose result is never read: the output head reads
//! the latent token of the last block only, so after that block's self-attention (whose
//! keys and values need every token) only the latent token goes on.
//!
//! Bits: every row is computed by the same kernels in the same order as in
//! [`Denoiser::forward`] (a GEMM row's bits do not depend on how many rows share the
//! call, nor does an attention query row's on the other queries, nor a layer norm row's
//! on the other rows), so the cached pass gives the plain pass's numbers exactly;
//! `cached_steps_give_the_bits_of_the_plain_forward` checks it.

use super::{Block, BlockKv, Denoiser, Memories};
use crate::autograd::Var;
use crate::hint::conditions::WindowConditions;
use crate::nn::module::Ctx;
use crate::nn::norm::AdaLayerNorm;
use crate::tensor::Tensor;

/// One AdaLN modulation of B rows, split: `shift`, `1 + scale` and `gate`, each `[B, C]`.
struct Modulation {
    shift: Vec<f32>,
    scale1: Vec<f32>,
    gate: Vec<f32>,
}

impl Modulation {
    /// Rows `index` of the modulations `m` `[U, 3C]` (shift | scale | gate).
    fn gather(m: &Tensor, index: &[usize], c: usize) -> Modulation {
        let row = |i: usize, k: usize| &m.data()[i * 3 * c + k * c..i * 3 * c + (k + 1) * c];
        let part =
            |k: usize| -> Vec<f32> { index.iter().flat_map(|&i| row(i, k)).copied().collect() };
        Modulation {
            shift: part(0),
            // The plain pass adds 1 with `add_scalar(1.0)`: the same single rounding.
            scale1: part(1).into_iter().map(|s| s + 1.0).collect(),
            gate: part(2),
        }
    }
}

/// `LN(x)·(1 + scale) + shift` `[B, T, C]`: [`AdaLayerNorm::apply`]'s first output, its
/// multiply and add fused in one pass (each still rounded on its own, as there).
fn modulate(norm: &AdaLayerNorm, x: &Var, m: &Modulation) -> Var {
    let ln = norm.norm.forward(x).value();
    let (b, c) = (x.shape()[0], x.shape()[2]);
    let per = ln.numel() / b;
    let mut y = Vec::with_capacity(ln.numel());
    for (i, rows) in ln.data().chunks_exact(per).enumerate() {
        let (s1, sh) = (&m.scale1[i * c..(i + 1) * c], &m.shift[i * c..(i + 1) * c]);
        for row in rows.chunks_exact(c) {
            y.extend(row.iter().zip(s1).zip(sh).map(|((&v, &s), &h)| v * s + h));
        }
    }
    Var::untracked(Tensor::from_vec(y, x.shape()))
}

/// The gated residual `x + gate·a` `[B, T, C]` (`gate` `[B, C]`), as `x.add(&g.mul(&a))`.
fn residual(x: &Var, gate: &[f32], a: &Var) -> Var {
    let (xv, av) = (x.value(), a.value());
    assert_eq!(
        xv.shape(),
        av.shape(),
        "Denoiser::forward_cached: residual {:?} and branch {:?}",
        xv.shape(),
        av.shape()
    );
    let (b, c) = (xv.shape()[0], xv.shape()[2]);
    let per = xv.numel() / b;
    let mut y = Vec::with_capacity(xv.numel());
    for i in 0..b {
        let g = &gate[i * c..(i + 1) * c];
        let (xs, as_) = (
            &xv.data()[i * per..(i + 1) * per],
            &av.data()[i * per..(i + 1) * per],
        );
        for (xr, ar) in xs.chunks_exact(c).zip(as_.chunks_exact(c)) {
            y.extend(xr.iter().zip(ar).zip(g).map(|((&x, &a), &g)| x + g * a));
        }
    }
    Var::untracked(Tensor::from_vec(y, xv.shape()))
}

/// What the denoiser computes from one window's conditions that does not change over
/// the diffusion steps of that window ([`Denoiser::window_cache`]): the projected
/// memories and history tokens, every block's memory keys/values, and every block's AdaLN
/// modulations for each step `t` of `0..diffusion_steps`.
pub struct WindowCache {
    mem: Memories,
    kv: Vec<BlockKv>,
    history: Option<Var>,
    /// `steps[t][block]`: the four modulations (self, partner, text, FF) at step t.
    steps: Vec<Vec<[Modulation; 4]>>,
    rows: usize,
}

impl Denoiser {
    /// The per-window part of [`Denoiser::forward`] for the condition rows `c`, to be
    /// reused by [`Denoiser::forward_cached`] at every diffusion step of the window.
    pub fn window_cache(&self, c: &WindowConditions) -> WindowCache {
        let b = c.rows();
        let d = self.config.hidden;
        // The distinct (t, window index, T_N) of the S·B rows; `of[t·B + i]` names row i's.
        let mut keys: Vec<(usize, usize, usize)> = Vec::new();
        let mut of = Vec::with_capacity(self.config.diffusion_steps * b);
        for t in 0..self.config.diffusion_steps {
            for i in 0..b {
                let key = (t, c.seq_index[i], c.total_frames[i]);
                of.push(keys.iter().position(|k| *k == key).unwrap_or_else(|| {
                    keys.push(key);
                    keys.len() - 1
                }));
            }
        }
        let column =
            |f: fn(&(usize, usize, usize)) -> usize| keys.iter().map(f).collect::<Vec<_>>();
        let cond = self.condition_rows(&column(|k| k.0), &column(|k| k.1), &column(|k| k.2));
        let mods: Vec<[Tensor; 4]> = self
            .blocks
            .iter()
            .map(|blk| blk.modulations(&cond).map(|m| (*m.value()).clone()))
            .collect();
        let steps = of
            .chunks_exact(b)
            .map(|rows| {
                mods.iter()
                    .map(|m| [0, 1, 2, 3].map(|k| Modulation::gather(&m[k], rows, d)))
                    .collect()
            })
            .collect();
        let mem = self.memories(c);
        let kv = self.blocks.iter().map(|blk| blk.memory_kv(&mem)).collect();
        WindowCache {
            history: self.history_tokens(c),
            mem,
            kv,
            steps,
            rows: b,
        }
    }

    /// [`Denoiser::forward`] with every row at diffusion step `t`, reusing the window's
    /// [`WindowCache`] (built from the same `c`): the same bits. Evaluation only (`ctx`
    /// must not train: the cached pass draws no dropout masks).
    pub fn forward_cached(
        &self,
        ctx: &Ctx,
        x_t: &Var,
        t: usize,
        c: &WindowConditions,
        cache: &WindowCache,
    ) -> Var {
        let b = cache.rows;
        assert!(
            c.rows() == b && t < self.config.diffusion_steps && x_t.shape()[0] == b,
            "Denoiser::forward_cached: {} condition rows, x_t {:?} and step {t} for a cache of {b} rows and {} steps",
            c.rows(),
            x_t.shape(),
            self.config.diffusion_steps
        );
        assert!(
            !ctx.is_training(),
            "Denoiser::forward_cached: evaluation only (train with Denoiser::forward)"
        );
        let mut x = self.tokens_with(x_t, cache.history.as_ref());
        let n = self.blocks.len();
        for (i, (blk, kv)) in self.blocks.iter().zip(&cache.kv).enumerate() {
            x = blk.forward_cached(ctx, &x, &cache.steps[t][i], kv, &cache.mem, i + 1 == n);
        }
        // After the last block x holds the latent token only.
        let last = x.reshape(&[b, self.config.hidden]);
        self.out.forward(&self.final_norm.forward(&last))
    }
}

impl Block {
    /// [`Block::forward`] in evaluation mode with split modulations `m`; when `last`,
    /// everything after the self-attention runs on the latent token alone and the
    /// result is `[B, 1, d]` (that token's row of the full result).
    fn forward_cached(
        &self,
        ctx: &Ctx,
        x: &Var,
        m: &[Modulation; 4],
        kv: &BlockKv,
        mem: &Memories,
        last: bool,
    ) -> Var {
        let y = modulate(&self.norm_self, x, &m[0]);
        let (x, a) = if last {
            let t = x.shape()[1];
            let a = self.self_attn.forward_self_last(ctx, &y);
            (x.narrow(1, t - 1, 1), a)
        } else {
            (x.clone(), self.self_attn.forward_self(ctx, &y, None))
        };
        let mut x = residual(&x, &m[0].gate, &a);
        if let (Some((_, mask)), Some(p)) = (&mem.partners, &kv.0) {
            let y = modulate(&self.norm_partner, &x, &m[1]);
            let a = self.partner_attn.forward_cross_kv(ctx, &y, p, Some(mask));
            x = residual(&x, &m[1].gate, &a);
        }
        let y = modulate(&self.norm_text, &x, &m[2]);
        let a = self
            .text_attn
            .forward_cross_kv(ctx, &y, &kv.1, Some(&mem.text_mask));
        x = residual(&x, &m[2].gate, &a);
        let y = modulate(&self.norm_ff, &x, &m[3]);
        let h = self.linear1.forward(&y).gelu();
        residual(&x, &m[3].gate, &self.linear2.forward(&h))
    }
}

/// Conditions and a perturbed model shared by the tests of the cached pass and of the
/// guided sampler.
#[cfg(test)]
pub(crate) mod fixtures {
    use crate::hint::canonical::H;
    use crate::hint::conditions::{PersonConditions, TextCondition, TEXT_DIM};
    use crate::hint::denoiser::Denoiser;
    use crate::hint::features::D;
    use crate::tensor::{SeededRng, Tensor};
    use std::sync::Arc;

    /// Three persons with two partners each, sharing one caption of `words` tokens;
    /// the last one's text dropped when `drop_last`.
    pub fn three_rows(rng: &mut SeededRng, words: usize, drop_last: bool) -> Vec<PersonConditions> {
        let text = Arc::new(TextCondition {
            words: Tensor::from_vec(rng.normal_vec(words * TEXT_DIM), &[words, TEXT_DIM]),
            sentence: rng.normal_vec(TEXT_DIM),
        });
        (0..3)
            .map(|i| PersonConditions {
                history: rng.normal_vec(H * D),
                partners: (0..2).map(|_| (rng.normal_vec(H * D), [0.3; 9])).collect(),
                text: text.clone(),
                text_dropped: drop_last && i == 2,
                seq_index: 3,
                total_frames: 120,
            })
            .collect()
    }

    /// Adds noise to every weight: the zero-initialised gates would hide the blocks.
    pub fn perturb(m: &Denoiser, rng: &mut SeededRng) {
        for (_, p) in crate::nn::module::named_params(m, "") {
            p.update(|t| {
                let e = rng.normal_vec(t.numel());
                t.data_mut()
                    .iter_mut()
                    .zip(e)
                    .for_each(|(x, e)| *x += 0.1 * e);
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::no_grad;
    use crate::hint::denoiser::DenoiserConfig;
    use crate::tensor::{SeededRng, Tensor};

    #[test]
    fn cached_steps_give_the_bits_of_the_plain_forward() {
        let mut rng = SeededRng::new(8);
        let rows = fixtures::three_rows(&mut rng, 5, true);
        let mut cfg = DenoiserConfig::preset("tiny", 8).unwrap();
        // Two blocks, so that a block before the last one is covered too.
        cfg.blocks = 2;
        for partners in [true, false] {
            cfg.switches.partners = partners;
            let m = Denoiser::new(cfg, 4);
            fixtures::perturb(&m, &mut rng);
            // The guidance branches as generation batches them: rows 3..6 repeat the
            // partners (and the shared text rows) of rows 0..3, so rows are shared.
            let c = WindowConditions::build(&rows, cfg.max_partners, None).with_unconditional();
            let cache = no_grad(|| m.window_cache(&c));
            for t in 0..cfg.diffusion_steps {
                let x = Var::constant(Tensor::randn(&[6, 8], t as u64));
                let (plain, cached) = no_grad(|| {
                    let p = m.forward(&Ctx::eval(), &x, &[t; 6], &c);
                    (p, m.forward_cached(&Ctx::eval(), &x, t, &c, &cache))
                });
                assert_eq!(plain.value().data(), cached.value().data(), "step {t}");
            }
        }
    }
}
