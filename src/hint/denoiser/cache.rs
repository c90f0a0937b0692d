//! The per-window cache of the denoiser for generation: everything a pass computes from
//! the window's conditions alone, kept across the S diffusion steps of that window.
//!
//! Of a `paper` block's weights, the partner and text key/value projections are 4·d² and
//! the four AdaLN modulations 12·d², out of 28·d²: with the memories' keys/values kept
//! and every step's modulation computed in one batch of S·B rows, each step reads
//! 12·d² per block instead of 28·d², and the modulation weights are read once per
//! window instead of S times.

use super::{BlockKv, Denoiser, Memories};
use crate::autograd::Var;
use crate::hint::conditions::WindowConditions;
use crate::nn::module::Ctx;

/// What the denoiser computes from one window's conditions that does not change over
/// the diffusion steps of that window ([`Denoiser::window_cache`]): the projected
/// memories, every block's memory keys/values, and every block's AdaLN modulations for
/// each step `t` of `0..diffusion_steps` (the condition depends on t and on the window
/// only, so all steps go through each modulation Linear in one batch of S·B rows).
pub struct WindowCache {
    mem: Memories,
    kv: Vec<BlockKv>,
    /// Per block, the four modulations `[S·B, 3d]`, rows `t·B..(t+1)·B` for step t.
    mods: Vec<[Var; 4]>,
    rows: usize,
}

impl Denoiser {
    /// The per-window part of [`Denoiser::forward`] for the condition rows `c`, to be
    /// reused by [`Denoiser::forward_cached`] at every diffusion step of the window.
    pub fn window_cache(&self, c: &WindowConditions) -> WindowCache {
        let b = c.rows();
        let steps = self.config.diffusion_steps;
        let t: Vec<usize> = (0..steps).flat_map(|t| std::iter::repeat_n(t, b)).collect();
        let all = WindowConditions {
            seq_index: c.seq_index.repeat(steps),
            total_frames: c.total_frames.repeat(steps),
            ..c.clone()
        };
        let cond = self.condition(&t, &all);
        let mem = self.memories(c);
        let kv = self.blocks.iter().map(|blk| blk.memory_kv(&mem)).collect();
        let mods = self
            .blocks
            .iter()
            .map(|blk| blk.modulations(&cond))
            .collect();
        WindowCache {
            mem,
            kv,
            mods,
            rows: b,
        }
    }

    /// [`Denoiser::forward`] with every row at diffusion step `t`, reusing the window's
    /// [`WindowCache`] (built from the same `c`): the same numbers, up to the rounding
    /// of a GEMM whose row count changed kernels (none for 2 persons).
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
            c.rows() == b && t < self.config.diffusion_steps,
            "Denoiser::forward_cached: {} condition rows and step {t} for a cache of {b} rows and {} steps",
            c.rows(),
            self.config.diffusion_steps
        );
        let x = self.tokens(x_t, c);
        let blocks = cache.mods.iter().zip(&cache.kv).map(|(m, kv)| {
            let step = |v: &Var| v.narrow(0, t * b, b);
            ([step(&m[0]), step(&m[1]), step(&m[2]), step(&m[3])], kv)
        });
        self.run(ctx, x, blocks, &cache.mem)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::no_grad;
    use crate::hint::canonical::H;
    use crate::hint::conditions::{PersonConditions, TextCondition, TEXT_DIM};
    use crate::hint::denoiser::DenoiserConfig;
    use crate::hint::features::D;
    use crate::tensor::{SeededRng, Tensor};
    use std::sync::Arc;

    #[test]
    fn cached_steps_give_the_bits_of_the_plain_forward() {
        let mut rng = SeededRng::new(8);
        let text = Arc::new(TextCondition {
            words: Tensor::from_vec(rng.normal_vec(5 * TEXT_DIM), &[5, TEXT_DIM]),
            sentence: rng.normal_vec(TEXT_DIM),
        });
        let rows: Vec<PersonConditions> = (0..3)
            .map(|i| PersonConditions {
                history: rng.normal_vec(H * D),
                partners: (0..2).map(|_| (rng.normal_vec(H * D), [0.3; 9])).collect(),
                text: text.clone(),
                text_dropped: i == 2,
                seq_index: 3,
                total_frames: 120,
            })
            .collect();
        let mut cfg = DenoiserConfig::preset("tiny", 8).unwrap();
        for partners in [true, false] {
            cfg.switches.partners = partners;
            let m = Denoiser::new(cfg, 4);
            // Zero-initialised gates would hide the blocks: give every weight noise.
            for (_, p) in crate::nn::module::named_params(&m, "") {
                p.update(|t| {
                    let e = rng.normal_vec(t.numel());
                    t.data_mut()
                        .iter_mut()
                        .zip(e)
                        .for_each(|(x, e)| *x += 0.1 * e);
                });
            }
            let c = WindowConditions::build(&rows, cfg.max_partners, None);
            let cache = no_grad(|| m.window_cache(&c));
            for t in 0..cfg.diffusion_steps {
                let x = Var::constant(Tensor::randn(&[3, 8], t as u64));
                let (plain, cached) = no_grad(|| {
                    let p = m.forward(&Ctx::eval(), &x, &[t; 3], &c);
                    (p, m.forward_cached(&Ctx::eval(), &x, t, &c, &cache))
                });
                assert_eq!(plain.value().data(), cached.value().data(), "step {t}");
            }
        }
    }
}
