//! Latent diffusion (METHOD-NOTES §2.2, DART's settings): S steps (default 10), the
//! cosine schedule of Nichol & Dhariwal, the model predicting the clean latent x₀,
//! fixed-small posterior variance, ancestral (DDPM) and DDIM samplers, classifier-free
//! guidance.
//!
//! ```text
//! ᾱ(t) = f(t)/f(0),  f(t) = cos²(((t/S) + 0.008)/1.008 · π/2),  β_t = min(1 − ᾱ_{t+1}/ᾱ_t, 0.999)
//! q_sample:   x_t = √ᾱ_t · x₀ + √(1 − ᾱ_t) · ε
//! posterior:  μ̃ = c₀ · x̂₀ + c_t · x_t,  c₀ = β_t √ᾱ_{t−1}/(1 − ᾱ_t),  c_t = (1 − ᾱ_{t−1}) √α_t/(1 − ᾱ_t)
//!             σ̃² = β_t (1 − ᾱ_{t−1})/(1 − ᾱ_t)           (ancestral: x_{t−1} = μ̃ + σ̃ z, none at t = 0)
//! DDIM (η=0): ε̂ = (x_t − √ᾱ_t x̂₀)/√(1 − ᾱ_t),  x_{t'} = √ᾱ_{t'} x̂₀ + √(1 − ᾱ_{t'}) ε̂
//! CFG:        x̂₀ = x̂₀_uncond + w · (x̂₀_cond − x̂₀_uncond)      (DART's w = 5, [`DEFAULT_GUIDANCE`])
//! ```
//!
//! Latents are divided by the VAE's latent std before diffusion and multiplied back
//! before decoding (DART's `latent_std`); this module works on the scaled latents.
//! Layout: every latent batch is a `[B, d_z]` tensor.

use crate::tensor::{SeededRng, Tensor};

/// DART's guidance weight (all its demos and evaluations use 5).
pub const DEFAULT_GUIDANCE: f32 = 5.0;
/// Default number of diffusion steps (DART, HINT).
pub const DEFAULT_STEPS: usize = 10;
/// Text-drop probability in training for classifier-free guidance (DART's `cond_mask_prob`).
pub const TEXT_DROP: f32 = 0.1;

/// Which sampler runs the reverse process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sampler {
    /// DDPM ancestral sampling over every step (DART's text rollout).
    Ancestral,
    /// Deterministic DDIM (η = 0) over every step.
    Ddim,
}

impl Sampler {
    /// `ancestral` or `ddim`.
    pub fn parse(s: &str) -> Result<Sampler, String> {
        match s {
            "ancestral" | "ddpm" => Ok(Sampler::Ancestral),
            "ddim" => Ok(Sampler::Ddim),
            _ => Err(format!("--sampler {s:?}: expected ancestral or ddim")),
        }
    }
}

/// The schedule's per-step constants.
#[derive(Clone, Debug)]
pub struct Diffusion {
    /// β_t, t = 0..S.
    pub betas: Vec<f64>,
    /// ᾱ_t.
    pub alphas_cumprod: Vec<f64>,
}

impl Diffusion {
    /// The cosine schedule with `steps` steps.
    pub fn cosine(steps: usize) -> Diffusion {
        assert!(steps >= 1, "Diffusion::cosine: zero steps");
        let f = |t: f64| {
            (((t / steps as f64) + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let betas: Vec<f64> = (0..steps)
            .map(|i| (1.0 - f(i as f64 + 1.0) / f(i as f64)).min(0.999))
            .collect();
        let mut acc = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc
            })
            .collect();
        Diffusion {
            betas,
            alphas_cumprod,
        }
    }

    /// Number of steps S.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// `x_t = √ᾱ_t x₀ + √(1−ᾱ_t) ε`, one step per row of `x0` `[B, d_z]`.
    pub fn q_sample(&self, x0: &Tensor, t: &[usize], noise: &Tensor) -> Tensor {
        assert!(
            x0.shape() == noise.shape() && x0.rank() == 2 && x0.shape()[0] == t.len(),
            "Diffusion::q_sample: x0 {:?}, noise {:?}, {} steps",
            x0.shape(),
            noise.shape(),
            t.len()
        );
        let dz = x0.shape()[1];
        let mut out = x0.data().to_vec();
        for (i, &ti) in t.iter().enumerate() {
            let a = self.alphas_cumprod[ti];
            let (sa, sn) = (a.sqrt() as f32, (1.0 - a).sqrt() as f32);
            let rows = out[i * dz..(i + 1) * dz].iter_mut();
            for (o, &n) in rows.zip(&noise.data()[i * dz..(i + 1) * dz]) {
                *o = sa * *o + sn * n;
            }
        }
        Tensor::from_vec(out, x0.shape())
    }

    /// One reverse step from `x_t` (all rows at step `t`) given the prediction `x0_hat`.
    /// Ancestral steps draw their noise from `rng`; DDIM draws nothing.
    pub fn step(
        &self,
        sampler: Sampler,
        x_t: &Tensor,
        x0_hat: &Tensor,
        t: usize,
        rng: &mut SeededRng,
    ) -> Tensor {
        if t == 0 {
            return x0_hat.clone();
        }
        let a_t = self.alphas_cumprod[t];
        let a_prev = self.alphas_cumprod[t - 1];
        let beta = self.betas[t];
        let xt = x_t.data();
        let x0 = x0_hat.data();
        let out: Vec<f32> = match sampler {
            Sampler::Ancestral => {
                let c0 = (beta * a_prev.sqrt() / (1.0 - a_t)) as f32;
                let ct = ((1.0 - a_prev) * (1.0 - beta).sqrt() / (1.0 - a_t)) as f32;
                let sigma = (beta * (1.0 - a_prev) / (1.0 - a_t)).sqrt() as f32;
                xt.iter()
                    .zip(x0)
                    .map(|(&x, &p)| c0 * p + ct * x + sigma * rng.normal())
                    .collect()
            }
            Sampler::Ddim => {
                let (sa, sn) = (a_t.sqrt() as f32, (1.0 - a_t).sqrt() as f32);
                let (sp, snp) = (a_prev.sqrt() as f32, (1.0 - a_prev).sqrt() as f32);
                xt.iter()
                    .zip(x0)
                    .map(|(&x, &p)| sp * p + snp * (x - sa * p) / sn)
                    .collect()
            }
        };
        Tensor::from_vec(out, x_t.shape())
    }

    /// Runs the reverse process from pure noise for `rows` latents of width `dz`.
    /// `model(x_t, t)` returns x̂₀ for every row at step t (with guidance already
    /// applied when the caller wants it, see [`guided`]).
    pub fn sample(
        &self,
        sampler: Sampler,
        rows: usize,
        dz: usize,
        rng: &mut SeededRng,
        mut model: impl FnMut(&Tensor, usize) -> Tensor,
    ) -> Tensor {
        let mut x = Tensor::from_vec(rng.normal_vec(rows * dz), &[rows, dz]);
        for t in (0..self.steps()).rev() {
            let x0 = model(&x, t);
            x = self.step(sampler, &x, &x0, t, rng);
        }
        x
    }
}

/// Classifier-free guidance on a doubled batch: rows `0..B` are conditional, rows
/// `B..2B` unconditional; returns `uncond + w·(cond − uncond)` `[B, d_z]`.
pub fn guided(both: &Tensor, w: f32) -> Tensor {
    let (b2, dz) = (both.shape()[0], both.shape()[1]);
    assert!(b2 % 2 == 0, "guided: odd batch {b2}");
    let b = b2 / 2;
    let (c, u) = both.data().split_at(b * dz);
    Tensor::from_vec(
        c.iter().zip(u).map(|(&c, &u)| u + w * (c - u)).collect(),
        &[b, dz],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ten-step constants quoted in METHOD-NOTES §2.2 (computed there from the formula).
    #[test]
    fn cosine_schedule_matches_darts_numbers() {
        let d = Diffusion::cosine(10);
        let betas = [
            0.02791, 0.07549, 0.12440, 0.17719, 0.23728, 0.30988, 0.40400, 0.53700, 0.74383,
            0.99900,
        ];
        let abar = [
            0.97209, 0.89871, 0.78691, 0.64748, 0.49384, 0.34081, 0.20312, 0.09405, 0.02409,
            0.000024,
        ];
        for t in 0..10 {
            assert!(
                (d.betas[t] - betas[t]).abs() < 2e-5,
                "beta {t}: {}",
                d.betas[t]
            );
            assert!(
                (d.alphas_cumprod[t] - abar[t]).abs() < 2e-5,
                "abar {t}: {}",
                d.alphas_cumprod[t]
            );
        }
    }

    /// With the exact x₀ oracle every sampler lands on x₀; q_sample at the last step is
    /// almost pure noise.
    #[test]
    fn samplers_recover_x0_from_an_oracle() {
        let d = Diffusion::cosine(10);
        let x0 = Tensor::from_vec(vec![0.5, -1.0, 2.0, 0.0, 1.5, -0.3], &[2, 3]);
        for s in [Sampler::Ancestral, Sampler::Ddim] {
            let mut rng = SeededRng::new(4);
            let out = d.sample(s, 2, 3, &mut rng, |_, _| x0.clone());
            assert_eq!(out.data(), x0.data());
        }
        let noise = Tensor::randn(&[2, 3], 1);
        let xt = d.q_sample(&x0, &[9, 9], &noise);
        for (a, n) in xt.data().iter().zip(noise.data()) {
            assert!((a - n).abs() < 0.01);
        }
        // DDIM from x_t with the oracle reproduces the noise-consistent x_{t-1}.
        let t = 5;
        let xt = d.q_sample(&x0, &[t, t], &noise);
        let prev = d.step(Sampler::Ddim, &xt, &x0, t, &mut SeededRng::new(0));
        let expect = d.q_sample(&x0, &[t - 1, t - 1], &noise);
        for (a, b) in prev.data().iter().zip(expect.data()) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    #[test]
    fn guidance_interpolates_and_extrapolates() {
        let both = Tensor::from_vec(vec![2.0, 1.0, 0.0, 1.0], &[2, 2]);
        assert_eq!(guided(&both, 1.0).data(), &[2.0, 1.0]);
        assert_eq!(guided(&both, 0.0).data(), &[0.0, 1.0]);
        assert_eq!(guided(&both, 5.0).data(), &[10.0, 1.0]);
    }
}
