//! Sampling one window's latents for a batch of condition rows: the reverse process
//! with classifier-free guidance (METHOD-NOTES §2.2), and how its two branches are
//! spread over the rayon pool.

use crate::autograd::{no_grad, Var};
use crate::hint::conditions::WindowConditions;
use crate::hint::denoiser::Denoiser;
use crate::hint::diffusion::{guided, Diffusion, Sampler};
use crate::nn::module::Ctx;
use crate::tensor::{SeededRng, Tensor};

/// Sampling settings.
#[derive(Clone, Copy, Debug)]
pub struct SampleOptions {
    /// Reverse-process sampler.
    pub sampler: Sampler,
    /// Classifier-free guidance weight (1 = no guidance, no doubled batch).
    pub guidance: f32,
}

impl Default for SampleOptions {
    fn default() -> Self {
        SampleOptions {
            sampler: Sampler::Ancestral,
            guidance: crate::hint::diffusion::DEFAULT_GUIDANCE,
        }
    }
}

/// The largest denoiser (bytes of weights) whose guidance branches
/// [`sample_latents`] runs side by side. Both branches read every weight at every step;
/// while the weights fit in the last-level cache (32 MiB on the 2-core EPYC this was
/// measured on) the second read is nearly free, and side by side wins: `small` (8 MiB)
/// 0.0055–0.0065 instead of 0.0079–0.0102 s per 2-person window at 2 threads. Larger
/// models stream their weights from memory, and reading them twice per step costs more
/// than the idle core saves: `paper` (245 MiB) 0.134–0.142 instead of 0.126–0.134 s.
pub const SIDE_BY_SIDE_BYTES: usize = 16 << 20;

/// Samples scaled-back latents `[B, d_z]` (ready for the decoder) for condition rows.
///
/// With guidance on more than one rayon thread and a denoiser whose weights fit in
/// [`SIDE_BY_SIDE_BYTES`], the conditional and the unconditional branch run side by
/// side, each as one pass over its B rows, rather than as one pass over 2B rows split
/// op by op: a generation pass is a chain of small ops, and two independent chains keep
/// both cores busy where one chain leaves a core waiting at every op too small to split.
/// Every row is computed by the same kernels either way (no op mixes rows of the batch),
/// so both give the same bits (`parallel_guidance_branches_give_the_batched_bits`).
pub fn sample_latents(
    denoiser: &Denoiser,
    diffusion: &Diffusion,
    conds: &WindowConditions,
    opts: SampleOptions,
    latent_std: f32,
    rng: &mut SeededRng,
) -> Tensor {
    let small = denoiser.num_params() * 4 <= SIDE_BY_SIDE_BYTES;
    let parallel = small && rayon::current_num_threads() > 1;
    sample_latents_with(denoiser, diffusion, conds, opts, latent_std, rng, parallel)
}

/// [`sample_latents`], choosing whether the guidance branches run side by side.
fn sample_latents_with(
    denoiser: &Denoiser,
    diffusion: &Diffusion,
    conds: &WindowConditions,
    opts: SampleOptions,
    latent_std: f32,
    rng: &mut SeededRng,
    parallel_branches: bool,
) -> Tensor {
    let b = conds.rows();
    let dz = denoiser.config.latent_dim;
    let cfg = opts.guidance != 1.0;
    if cfg && parallel_branches {
        let x = guided_side_by_side(denoiser, diffusion, conds, opts, b, dz, rng);
        let v: Vec<f32> = x.data().iter().map(|&z| z * latent_std).collect();
        return Tensor::from_vec(v, &[b, dz]);
    }
    let both = if cfg {
        conds.with_unconditional()
    } else {
        conds.clone()
    };
    let ctx = Ctx::eval();
    let x = no_grad(|| {
        // The memories' keys/values and the AdaLN modulations of every step depend
        // on the window only: compute them once, not at each of the S steps.
        let cache = denoiser.window_cache(&both);
        diffusion.sample(opts.sampler, b, dz, rng, |x, t| {
            let input = if cfg {
                Tensor::from_vec([x.data(), x.data()].concat(), &[2 * b, dz])
            } else {
                x.clone()
            };
            let out = denoiser.forward_cached(&ctx, &Var::constant(input), t, &both, &cache);
            let out = out.value();
            if cfg {
                guided(&out, opts.guidance)
            } else {
                (*out).clone()
            }
        })
    });
    let v: Vec<f32> = x.data().iter().map(|&z| z * latent_std).collect();
    Tensor::from_vec(v, &[b, dz])
}

/// The guided sampler with the two branches on two rayon tasks per step (see
/// [`sample_latents`]); returns the unscaled latents `[B, d_z]`.
fn guided_side_by_side(
    denoiser: &Denoiser,
    diffusion: &Diffusion,
    conds: &WindowConditions,
    opts: SampleOptions,
    b: usize,
    dz: usize,
    rng: &mut SeededRng,
) -> Tensor {
    let uncond = conds.unconditional();
    // The tape, `no_grad` and a `Ctx` are per thread: each task has its own.
    let (cache_c, cache_u) = rayon::join(
        || no_grad(|| denoiser.window_cache(conds)),
        || no_grad(|| denoiser.window_cache(&uncond)),
    );
    diffusion.sample(opts.sampler, b, dz, rng, |x, t| {
        let run = |c: &WindowConditions, cache| {
            let input = Var::constant(x.clone());
            no_grad(|| {
                denoiser
                    .forward_cached(&Ctx::eval(), &input, t, c, cache)
                    .value()
            })
        };
        let (c, u) = rayon::join(|| run(conds, &cache_c), || run(&uncond, &cache_u));
        let both = Tensor::from_vec([c.data(), u.data()].concat(), &[2 * b, dz]);
        guided(&both, opts.guidance)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parallel_guidance_branches_give_the_batched_bits() {
        use crate::hint::denoiser::cache::fixtures;
        use crate::hint::denoiser::DenoiserConfig;
        let mut rng = SeededRng::new(11);
        let rows = fixtures::three_rows(&mut rng, 4, false);
        let mut cfg = DenoiserConfig::preset("tiny", 8).unwrap();
        cfg.blocks = 2;
        let m = Denoiser::new(cfg, 5);
        fixtures::perturb(&m, &mut rng);
        let c = WindowConditions::build(&rows, cfg.max_partners, None);
        let diffusion = Diffusion::cosine(cfg.diffusion_steps);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let run = |parallel: bool| {
            pool.install(|| {
                let mut r = SeededRng::new(3);
                let opts = SampleOptions::default();
                sample_latents_with(&m, &diffusion, &c, opts, 0.7, &mut r, parallel)
            })
        };
        let (side, batched) = (run(true), run(false));
        let bits = |t: &Tensor| t.data().iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&side), bits(&batched));
        // Guidance matters here, so the test would see a branch computed wrongly.
        let mut r = SeededRng::new(3);
        let plain = SampleOptions {
            guidance: 1.0,
            ..SampleOptions::default()
        };
        let unguided =
            pool.install(|| sample_latents_with(&m, &diffusion, &c, plain, 0.7, &mut r, true));
        assert_ne!(bits(&unguided), bits(&batched));
    }
}
