//! Stage II validation in metres (used by `hint train diffusion`).
//!
//! The latent denoising loss says how well x̂₀ matches the encoded latent, but not how
//! close the motion the model would *generate* is to the data, and a normalised-feature
//! MSE through the decoder mostly measures the frozen VAE's own error (a few
//! near-constant rotation channels dominate it). So each validation set also reports
//! MPJPE in metres:
//!
//! - `sampled`: the full sampler (all S reverse steps, classifier-free guidance as in
//!   generation, [`SampleOptions::default`]) from a fixed seed, decoded, against the
//!   ground-truth future;
//! - `x0`: one denoiser call at a low step `t` on `q_sample(μ/σ_z, t, ε)` (fixed ε),
//!   decoded: does the denoiser keep what the noisy latent still says?
//! - `x0_last`: the same at t = S − 1 (almost pure noise): the model's one-shot guess
//!   of the future from the conditions alone;
//! - two VAE baselines ([`ValWindows::baselines`]), computed once: the floor
//!   `Dec(μ, h)` with `μ = Enc(h, f)`, which no latent beats on average, and
//!   `Dec(0, h)`, what ignoring the future gives.
//!
//! Reading them: `x0` should approach the floor, `x0_last` should fall below `Dec(0)`.
//! `sampled` compares one sample with one ground truth: where the future is uncertain
//! a good sampler spreads its samples and a mean guess does not, so `sampled` stays
//! above `x0_last` even for a perfect model, and an under-dispersed sampler scores
//! better than a faithful one. Read it for trends and divergence, not as a target.
//!
//! Every row is one person of a scene window with its ground-truth history. Positions
//! are the first `3·J` channels of the de-normalised D-wide frames, each person in its
//! own canonical frame (the same frame for the prediction and the ground truth), so no
//! world transform is needed. MPJPE = mean over rows, K frames and J joints of the
//! Euclidean distance.

use crate::autograd::{no_grad, Var};
use crate::hint::canonical::K;
use crate::hint::conditions::{TextCondition, WindowConditions};
use crate::hint::dataset::Clip;
use crate::hint::denoiser::Denoiser;
use crate::hint::diffusion::Diffusion;
use crate::hint::features::D;
use crate::hint::generate::{sample_latents, MotionCodec, SampleOptions};
use crate::hint::skeleton::J;
use crate::hint::train_diffusion::{step_loss, SceneRows, StepConfig};
use crate::nn::module::Ctx;
use crate::tensor::{SeededRng, Tensor};
use serde::Serialize;
use std::sync::Arc;

/// Up to `n` `(clip, window start)` pairs spread over `clips`: picks go to the clips in
/// turn (a clip whose windows are used up drops out), and each clip's picks are evenly
/// spaced over its windows. Deterministic: the same clips give the same windows.
pub fn spread_windows(clips: &[Clip], n: usize) -> Vec<(usize, usize)> {
    let starts: Vec<Vec<usize>> = clips.iter().map(Clip::window_starts).collect();
    let mut quota = vec![0usize; clips.len()];
    let mut left = n;
    while left > 0 {
        let before = left;
        for (q, s) in quota.iter_mut().zip(&starts) {
            if left > 0 && *q < s.len() {
                *q += 1;
                left -= 1;
            }
        }
        if left == before {
            break;
        }
    }
    let mut out = Vec::new();
    for (ci, (s, &q)) in starts.iter().zip(&quota).enumerate() {
        // The centre of each of `q` equal parts of the clip's windows.
        out.extend((0..q).map(|i| (ci, s[(2 * i + 1) * s.len() / (2 * q)])));
    }
    out
}

/// MPJPE in metres between normalised `[R, K, D]` frames and de-normalised ground-truth
/// joints `[R, K, J, 3]` (both in each row's canonical frame).
pub fn mpjpe(codec: &dyn MotionCodec, normalised: &[f32], gt_joints: &[f32]) -> f32 {
    let (mean, std) = codec.stats();
    let frames = normalised.len() / D;
    assert_eq!(
        gt_joints.len(),
        frames * J * 3,
        "mpjpe: {frames} frames vs {} joint coordinates",
        gt_joints.len()
    );
    let mut sum = 0.0f64;
    for (row, g) in normalised
        .chunks_exact(D)
        .zip(gt_joints.chunks_exact(J * 3))
    {
        for j in 0..J {
            let mut d2 = 0.0f64;
            for a in 0..3 {
                let c = j * 3 + a;
                let p = row[c] * std[c] + mean[c];
                d2 += f64::from(p - g[c]).powi(2);
            }
            sum += d2.sqrt();
        }
    }
    (sum / (frames * J).max(1) as f64) as f32
}

/// The numbers of one validation pass over one set.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Validation {
    /// Latent denoising MSE (random steps and noise from a fixed seed, text kept).
    pub denoise: f32,
    /// Decoded normalised-feature MSE of the same pass (mostly the VAE's own error).
    pub rec: f32,
    /// MPJPE (m) of the full guided sampler's decoded future.
    pub sampled_mpjpe: f32,
    /// MPJPE (m) of the decoded x̂₀ at the low step.
    pub x0_mpjpe: f32,
    /// MPJPE (m) of the decoded x̂₀ at the last step S − 1.
    pub x0_last_mpjpe: f32,
}

impl Validation {
    /// Every number NaN: no validation has run yet.
    pub fn nan() -> Validation {
        Validation {
            denoise: f32::NAN,
            rec: f32::NAN,
            sampled_mpjpe: f32::NAN,
            x0_mpjpe: f32::NAN,
            x0_last_mpjpe: f32::NAN,
        }
    }
}

/// The VAE's own MPJPE (m) on a validation set, independent of the denoiser.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Baselines {
    /// `Dec(μ, h)`, μ the encoder mean of the ground truth: the floor.
    pub floor: f32,
    /// `Dec(0, h)`: the decoder given the history alone.
    pub zero: f32,
}

/// A fixed set of validation windows, batched once.
pub struct ValWindows {
    /// The scenes (ground-truth histories, one text each).
    pub scenes: Vec<SceneRows>,
    conds: WindowConditions,
    /// `[R, K, D]` normalised ground-truth futures, R = Σ persons.
    future: Tensor,
    /// `[R, K, J, 3]` de-normalised ground-truth joints.
    gt_joints: Vec<f32>,
}

impl ValWindows {
    /// Batches `scenes` (rows scene-major, persons in order; partners in slot order).
    pub fn new(scenes: Vec<SceneRows>, codec: &dyn MotionCodec, max_partners: usize) -> Self {
        let rows: Vec<_> = scenes.iter().flat_map(|s| s.conditions(codec)).collect();
        let conds = WindowConditions::build(&rows, max_partners, None);
        let future: Vec<f32> = scenes.iter().flat_map(|s| s.futures.concat()).collect();
        let (mean, std) = codec.stats();
        let gt_joints = future
            .chunks_exact(D)
            .flat_map(|row| (0..J * 3).map(move |c| row[c] * std[c] + mean[c]))
            .collect();
        let r = rows.len();
        ValWindows {
            scenes,
            conds,
            future: Tensor::from_vec(future, &[r, K, D]),
            gt_joints,
        }
    }

    /// The windows [`spread_windows`] picks from `clips` (no augmentation), each with
    /// its clip's first caption's condition from `text`.
    pub fn from_clips(
        clips: &[Clip],
        n: usize,
        codec: &dyn MotionCodec,
        max_partners: usize,
        mut text: impl FnMut(&str) -> Result<Arc<TextCondition>, String>,
    ) -> Result<ValWindows, String> {
        let scenes = spread_windows(clips, n)
            .into_iter()
            .map(|(c, start)| {
                let clip = &clips[c];
                let caption = clip.scene.captions.first().map_or("", String::as_str);
                Ok(SceneRows::from_window(
                    &clip.window(start),
                    codec,
                    text(caption)?,
                    clip.scene.frames(),
                ))
            })
            .collect::<Result<Vec<_>, String>>()?;
        Ok(ValWindows::new(scenes, codec, max_partners))
    }

    /// Number of rows R.
    pub fn rows(&self) -> usize {
        self.conds.rows()
    }

    fn decode_mpjpe(&self, codec: &dyn MotionCodec, z: Tensor) -> f32 {
        let eval = Ctx::eval();
        let history = Var::constant(self.conds.history.clone());
        let dec = no_grad(|| codec.decode(&eval, &Var::constant(z), &history));
        mpjpe(codec, dec.value().data(), &self.gt_joints)
    }

    /// The encoder means `μ` `[R, d_z]` (unscaled) of the ground-truth futures.
    fn posterior_means(&self, codec: &dyn MotionCodec) -> Tensor {
        let eval = Ctx::eval();
        let history = Var::constant(self.conds.history.clone());
        let future = Var::constant(self.future.clone());
        let (mu, _) = no_grad(|| codec.encode(&eval, &history, &future));
        (*mu.value()).clone()
    }

    /// The VAE baselines of this set.
    pub fn baselines(&self, codec: &dyn MotionCodec) -> Baselines {
        let mu = self.posterior_means(codec);
        let zero = Tensor::zeros(mu.shape());
        Baselines {
            floor: self.decode_mpjpe(codec, mu),
            zero: self.decode_mpjpe(codec, zero),
        }
    }

    /// MPJPE (m) of the decoded x̂₀ at step `t` from `x0` `[R, d_z]` (scaled latents).
    #[allow(clippy::too_many_arguments)]
    fn x0_mpjpe(
        &self,
        model: &Denoiser,
        codec: &dyn MotionCodec,
        diffusion: &Diffusion,
        x0: &Tensor,
        t: usize,
        rng: &mut SeededRng,
    ) -> f32 {
        let t = vec![t.min(diffusion.steps() - 1); self.rows()];
        let noise = Tensor::from_vec(rng.normal_vec(x0.numel()), x0.shape());
        let xt = diffusion.q_sample(x0, &t, &noise);
        let x0_hat = no_grad(|| model.forward(&Ctx::eval(), &Var::constant(xt), &t, &self.conds));
        let sd = codec.latent_std();
        let z: Vec<f32> = x0_hat.value().data().iter().map(|v| v * sd).collect();
        self.decode_mpjpe(codec, Tensor::from_vec(z, x0.shape()))
    }

    /// One validation pass. `low_t` is the step of the `x0` metric; `seed` fixes every
    /// random draw, so two passes differ only by the weights.
    pub fn validate(
        &self,
        model: &Denoiser,
        codec: &dyn MotionCodec,
        diffusion: &Diffusion,
        cfg: &StepConfig,
        low_t: usize,
        seed: u64,
    ) -> Validation {
        let mut rng = SeededRng::new(seed);
        let mut vcfg = *cfg;
        vcfg.text_drop = 0.0;
        let (_, losses) = no_grad(|| {
            step_loss(
                model,
                codec,
                diffusion,
                &self.scenes,
                &vcfg,
                &Ctx::eval(),
                &mut rng,
            )
        });
        let sd = codec.latent_std();
        let z = sample_latents(
            model,
            diffusion,
            &self.conds,
            SampleOptions::default(),
            sd,
            &mut rng,
        );
        let sampled_mpjpe = self.decode_mpjpe(codec, z);
        // x̂₀ from the posterior mean (no VAE sampling noise in the target).
        let mu = self.posterior_means(codec);
        let x0 = Tensor::from_vec(mu.data().iter().map(|m| m / sd).collect(), mu.shape());
        let last = diffusion.steps() - 1;
        Validation {
            denoise: losses.denoise,
            rec: losses.rec,
            sampled_mpjpe,
            x0_mpjpe: self.x0_mpjpe(model, codec, diffusion, &x0, low_t, &mut rng),
            x0_last_mpjpe: self.x0_mpjpe(model, codec, diffusion, &x0, last, &mut rng),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::hint::generate::StatsOnlyCodec as Stats;

    #[test]
    fn mpjpe_is_the_mean_joint_distance_in_metres() {
        let codec = Stats(vec![0.5; D], vec![2.0; D]);
        let frames = 3;
        let gt: Vec<f32> = (0..frames * J * 3).map(|i| (i % 7) as f32 * 0.1).collect();
        // Prediction: every joint moved by (0.3, 0, 0.4) m (0.5 m away), normalised.
        let mut pred = vec![0.0f32; frames * D];
        for f in 0..frames {
            for j in 0..J {
                let shift = [0.3, 0.0, 0.4];
                for a in 0..3 {
                    let g = gt[(f * J + j) * 3 + a];
                    pred[f * D + j * 3 + a] = (g + shift[a] - 0.5) / 2.0;
                }
            }
        }
        let e = mpjpe(&codec, &pred, &gt);
        assert!((e - 0.5).abs() < 1e-5, "{e}");
        // Channels past the positions do not count.
        for f in 0..frames {
            pred[f * D + J * 3] = 100.0;
        }
        assert!((mpjpe(&codec, &pred, &gt) - 0.5).abs() < 1e-5);
    }

    #[test]
    fn spread_windows_cover_every_clip_evenly() {
        use crate::hint::skeleton::{PersonMotion, Scene};
        let clip = |frames: usize| {
            let person = || PersonMotion::from_positions(vec![[glam::Vec3::ZERO; J]; frames]);
            Clip::new(Scene {
                id: format!("{frames}"),
                persons: vec![person(), person()],
                fps: 30.0,
                captions: Vec::new(),
            })
        };
        // 10 windows (frames 0, 16, ..., 144) and 1 window.
        let clips = [clip(10 * K + 20), clip(25)];
        assert_eq!(clips[0].window_starts().len(), 10);
        assert_eq!(clips[1].window_starts().len(), 1);
        let w = spread_windows(&clips, 5);
        // Clip 1 has one window; clip 0 takes the other 4 picks (centres of 4 quarters).
        assert_eq!(w, vec![(0, K), (0, 3 * K), (0, 6 * K), (0, 8 * K), (1, 0)]);
        assert!(spread_windows(&clips, 0).is_empty());
        assert_eq!(spread_windows(&clips, 100).len(), 11);
    }
}
