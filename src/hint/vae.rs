//! The motion VAE of Stage I (paper §3.2, §3.4, App. B.1, Table B-2), in DART's
//! "all-encoder" form (METHOD-NOTES §1.2).
//!
//! One window is H = 4 history + K = 16 future frames of W-wide normalised features.
//! In the **Canonicalized Latent Space** (CLS, the paper's method) a window is one
//! person's motion in that person's own canonical frame (W = 262, [`crate::hint::canonical`]);
//! in the **Joint Multi-Human Latent Space** (JMLS, the Table 3 baseline) a window is
//! both persons' motion in person 1's canonical frame, concatenated per frame
//! (W = 2·262: `[person 1 | person 2 in person 1's frame]`).
//!
//! ```text
//! encoder: [g_μ ; g_σ ; E(h_1..h_H) ; E(f_1..f_K)] + PE_enc → skip transformer → tokens 0, 1
//!          → Linear(C → d_z) → μ, log σ² (clamped to [−10, 10]);  z = μ + σ·ε
//! decoder: [Linear(d_z → C)(z) ; E(h_1..h_H) ; 0 × K] + PE_dec → skip transformer
//!          → last K tokens → Linear(C → W) = normalised future frames
//! ```
//!
//! E is one `Linear(W → C)` shared by encoder and decoder (DART's `skel_embedding`).
//! Layouts: `history` `[B, H, W]`, `future` `[B, K, W]`, `z`/`μ`/`log σ²` `[B, d_z]`.
//!
//! ## API used by the diffusion stage
//! - [`MotionVae::encode`]`(ctx, history, future) -> (μ, log σ²)`;
//!   [`MotionVae::encode_sample`] adds the reparameterised `z`.
//! - [`MotionVae::decode`]`(ctx, z, history) -> future` (normalised features).
//! - [`MotionVae::latent_std`]: the scalar std of encoded latents (DART's
//!   `latent_std`); the denoiser works on `z / latent_std`.
//! - [`MotionVae::load`] / [`MotionVae::save`] from a model folder
//!   (`model.safetensors` + `config.json`), [`MotionVae::stats`] for normalising.
//! - [`MotionVae::to_world`]: decoded normalised frames → world joints, given the
//!   window's canonical transform.

// Joint and feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::autograd::{concat, Var};
use crate::hint::canonical::{Rigid, H, K};
use crate::hint::features::D;
use crate::hint::skeleton::{Pose, J};
use crate::nn::checkpoint::{self, ModelConfig, NormStats};
use crate::nn::embedding::LearnedPositionalEncoding;
use crate::nn::linear::Linear;
use crate::nn::module::{named_params, shapes, Ctx, Module, ParamVisitor};
use crate::nn::skip_transformer::SkipTransformer;
use crate::nn::transformer::{Activation, EncoderLayerConfig};
use crate::tensor::{SeededRng, Tensor};
use glam::Vec3;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

// The window helpers live in their own file; these paths are part of the VAE's API.
pub use crate::hint::vae_window::{
    denormalize_rows, normalize_rows, stack_windows, vae_windows, window_stats, VaeWindow,
};

/// Architecture name written into checkpoints.
pub const ARCHITECTURE: &str = "hint-motion-vae";
/// Weights file inside a model folder.
pub const MODEL_FILE: &str = "model.safetensors";
/// Human-readable copy of the config inside a model folder.
pub const CONFIG_FILE: &str = "config.json";
/// Maximal decoded LogVar magnitude (DART clamps log σ² to [−10, 10]).
pub const LOGVAR_CLAMP: f32 = 10.0;

/// Which latent space a VAE models (Table 3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LatentSpace {
    /// CLS: one person per window, in that person's canonical frame (W = 262).
    Canonical,
    /// JMLS: persons 1 and 2 per window, both in person 1's canonical frame (W = 524).
    Joint,
}

impl LatentSpace {
    /// Parses `canonical` / `joint` (CLI argument `--latent`).
    pub fn parse(s: &str) -> Result<LatentSpace, String> {
        match s {
            "canonical" | "cls" => Ok(LatentSpace::Canonical),
            "joint" | "jmls" => Ok(LatentSpace::Joint),
            _ => Err(format!(
                "--latent {s:?}: expected `canonical` (CLS) or `joint` (JMLS)"
            )),
        }
    }

    /// Persons per window (1 for CLS, 2 for JMLS).
    pub fn persons(self) -> usize {
        match self {
            LatentSpace::Canonical => 1,
            LatentSpace::Joint => 2,
        }
    }

    /// Short name (`canonical` / `joint`).
    pub fn name(self) -> &'static str {
        match self {
            LatentSpace::Canonical => "canonical",
            LatentSpace::Joint => "joint",
        }
    }
}

/// The VAE's sizes (Table B-2 for the `paper` preset).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VaeConfig {
    /// CLS or JMLS.
    pub latent: LatentSpace,
    /// Feature width W of a frame (262 × persons per window).
    pub feature_dim: usize,
    /// d_z.
    pub latent_dim: usize,
    /// Hidden width C of the transformer.
    pub hidden: usize,
    /// Feed-forward width.
    pub ff: usize,
    /// Layers per skip transformer (odd).
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// Dropout probability.
    pub dropout: f32,
}

impl VaeConfig {
    /// A named preset: `paper` (Table B-2: d_z 256, C 512, ff 1024, 5 layers, 4 heads,
    /// dropout 0.1), `small` (d_z 128, C 128, ff 256, 3 layers, 4 heads, dropout 0.1:
    /// 967,430 parameters for CLS, 1,034,764 for JMLS; sized to train on 2 CPU cores in minutes) or `tiny`
    /// (tests: d_z 16, C 32, ff 64, 1 layer, 2 heads, no dropout).
    pub fn preset(name: &str, latent: LatentSpace) -> Result<VaeConfig, String> {
        let (latent_dim, hidden, ff, layers, heads, dropout) = match name {
            "paper" => (256, 512, 1024, 5, 4, 0.1),
            "small" => (128, 128, 256, 3, 4, 0.1),
            "tiny" => (16, 32, 64, 1, 2, 0.0),
            _ => {
                return Err(format!(
                    "--preset {name:?}: expected `paper`, `small` or `tiny`"
                ))
            }
        };
        Ok(VaeConfig {
            latent,
            feature_dim: D * latent.persons(),
            latent_dim,
            hidden,
            ff,
            layers,
            heads,
            dropout,
        })
    }

    fn layer(&self) -> EncoderLayerConfig {
        EncoderLayerConfig {
            d_model: self.hidden,
            heads: self.heads,
            ff: self.ff,
            dropout: self.dropout,
            activation: Activation::Gelu,
            norm_first: false,
            eps: 1e-5,
        }
    }
}

/// What a model folder's config holds besides the weights.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct VaeMeta {
    config: VaeConfig,
    latent_std: f32,
    /// Absent in models saved before the field existed.
    #[serde(default)]
    bone_lengths: Option<Vec<f32>>,
}

/// The motion VAE (module docs). Parameter names follow DART's `AutoMldVae`.
pub struct MotionVae {
    /// Sizes.
    pub config: VaeConfig,
    /// Preset name it was built from.
    pub preset: String,
    /// Per-channel normalisation of the W-wide frames.
    pub stats: NormStats,
    latent_std: f32,
    bone_lengths: Option<[f32; J]>,
    skel_embedding: Linear,
    global_motion_token: Var,
    encoder_pe: LearnedPositionalEncoding,
    decoder_pe: LearnedPositionalEncoding,
    encoder: SkipTransformer,
    encoder_latent_proj: Linear,
    decoder_latent_proj: Linear,
    decoder: SkipTransformer,
    final_layer: Linear,
}

impl Module for MotionVae {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.child("skel_embedding", &self.skel_embedding);
        v.param("global_motion_token", &self.global_motion_token);
        v.child("query_pos_encoder", &self.encoder_pe);
        v.child("query_pos_decoder", &self.decoder_pe);
        v.child("encoder", &self.encoder);
        v.child("encoder_latent_proj", &self.encoder_latent_proj);
        v.child("decoder_latent_proj", &self.decoder_latent_proj);
        v.child("decoder", &self.decoder);
        v.child("final_layer", &self.final_layer);
    }
}

impl MotionVae {
    /// A freshly initialised VAE; `stats` must be W wide. `latent_std` starts at 1.
    pub fn new(config: VaeConfig, preset: &str, stats: NormStats, seed: u64) -> MotionVae {
        assert_eq!(
            stats.mean.len(),
            config.feature_dim,
            "MotionVae::new: stats width {} vs feature width {}",
            stats.mean.len(),
            config.feature_dim
        );
        let mut rng = SeededRng::new(seed);
        let c = config.hidden;
        let tokens = Tensor::from_vec(rng.normal_vec(2 * c), &[2, c]);
        MotionVae {
            config,
            preset: preset.to_string(),
            stats,
            latent_std: 1.0,
            bone_lengths: None,
            skel_embedding: Linear::new(config.feature_dim, c, true, &mut rng),
            global_motion_token: Var::param(tokens),
            encoder_pe: LearnedPositionalEncoding::new(2 + H + K, c, &mut rng),
            decoder_pe: LearnedPositionalEncoding::new(1 + H + K, c, &mut rng),
            encoder: SkipTransformer::new(config.layer(), config.layers, &mut rng),
            encoder_latent_proj: Linear::new(c, config.latent_dim, true, &mut rng),
            decoder_latent_proj: Linear::new(config.latent_dim, c, true, &mut rng),
            decoder: SkipTransformer::new(config.layer(), config.layers, &mut rng),
            final_layer: Linear::new(c, config.feature_dim, true, &mut rng),
        }
    }

    /// Number of trainable scalars.
    pub fn num_params(&self) -> usize {
        crate::nn::module::count_params(self)
    }

    /// The scalar std of encoded latents (1 until [`MotionVae::set_latent_std`]).
    pub fn latent_std(&self) -> f32 {
        self.latent_std
    }

    /// Sets the latent scale (the trainer measures it before saving).
    pub fn set_latent_std(&mut self, s: f32) {
        self.latent_std = s;
    }

    /// The median length (metres) of each joint's bone from its parent over the training
    /// data (index 0, the pelvis, is 0), recorded by `hint train vae`; `None` for models
    /// saved before it was. Generation builds its standing rest pose from it.
    pub fn bone_lengths(&self) -> Option<[f32; J]> {
        self.bone_lengths
    }

    /// Records the training data's bone lengths ([`MotionVae::bone_lengths`]).
    pub fn set_bone_lengths(&mut self, lengths: [f32; J]) {
        self.bone_lengths = Some(lengths);
    }

    fn check(&self, what: &str, x: &Var, t: usize) {
        let s = x.shape();
        assert!(
            s.len() == 3 && s[1] == t && s[2] == self.config.feature_dim,
            "MotionVae::{what}: input {s:?} is not [B, {t}, {}]",
            self.config.feature_dim
        );
    }

    /// Encodes normalised `history` `[B, H, W]` and `future` `[B, K, W]` into
    /// `(μ, log σ²)`, each `[B, d_z]`, log σ² clamped to [−10, 10].
    pub fn encode(&self, ctx: &Ctx, history: &Var, future: &Var) -> (Var, Var) {
        self.check("encode(history)", history, H);
        self.check("encode(future)", future, K);
        let b = history.shape()[0];
        let c = self.config.hidden;
        let frames = self.skel_embedding.forward(&concat(&[history, future], 1));
        let tokens = Var::constant(Tensor::zeros(&[b, 2, c])).add(&self.global_motion_token);
        let x = self.encoder_pe.forward(&concat(&[&tokens, &frames], 1));
        // Only the two distribution tokens are read.
        let y = self.encoder.forward_rows(ctx, &x, None, 0, 2);
        let dist = self.encoder_latent_proj.forward(&y);
        let dz = self.config.latent_dim;
        let mu = dist.narrow(1, 0, 1).reshape(&[b, dz]);
        let logvar = dist
            .narrow(1, 1, 1)
            .reshape(&[b, dz])
            .clamp(-LOGVAR_CLAMP, LOGVAR_CLAMP);
        (mu, logvar)
    }

    /// [`MotionVae::encode`] plus the reparameterised sample `z = μ + exp(½ log σ²)·ε`,
    /// ε ~ N(0, I) drawn from `eps_seed`. Returns `(z, μ, log σ²)`, each `[B, d_z]`.
    pub fn encode_sample(
        &self,
        ctx: &Ctx,
        history: &Var,
        future: &Var,
        eps_seed: u64,
    ) -> (Var, Var, Var) {
        let (mu, logvar) = self.encode(ctx, history, future);
        let eps = Var::constant(Tensor::randn(mu.shape(), eps_seed));
        let z = mu.add(&logvar.mul_scalar(0.5).exp().mul(&eps));
        (z, mu, logvar)
    }

    /// Decodes `z` `[B, d_z]` with the normalised `history` `[B, H, W]` into the
    /// normalised future `[B, K, W]`.
    pub fn decode(&self, ctx: &Ctx, z: &Var, history: &Var) -> Var {
        self.check("decode(history)", history, H);
        let b = history.shape()[0];
        assert!(
            z.shape() == [b, self.config.latent_dim],
            "MotionVae::decode: z {:?} is not [{b}, {}]",
            z.shape(),
            self.config.latent_dim
        );
        let c = self.config.hidden;
        let zt = self.decoder_latent_proj.forward(z).reshape(&[b, 1, c]);
        let hist = self.skel_embedding.forward(history);
        let queries = Var::constant(Tensor::zeros(&[b, K, c]));
        let x = self.decoder_pe.forward(&concat(&[&zt, &hist, &queries], 1));
        // Only the K query tokens are read.
        let y = self.decoder.forward_rows(ctx, &x, None, 1 + H, K);
        self.final_layer.forward(&y)
    }

    /// Normalises rows of width W in place.
    pub fn normalize(&self, x: &mut [f32]) {
        normalize_rows(&self.stats, x);
    }

    /// De-normalises rows of width W in place.
    pub fn denormalize(&self, x: &mut [f32]) {
        denormalize_rows(&self.stats, x);
    }

    /// Decoded normalised frames `[T, W]` → world joints, one `[T]` pose list per person
    /// of the window (1 for CLS, 2 for JMLS). `transform` is the window's canonical
    /// transform (world → the frame the window is expressed in: the person's own for
    /// CLS, person 1's for JMLS); its inverse takes the positions back to the world.
    pub fn to_world(&self, normalized: &[f32], transform: &Rigid) -> Vec<Vec<Pose>> {
        let mut x = normalized.to_vec();
        self.denormalize(&mut x);
        let back = transform.inverse();
        let w = self.config.feature_dim;
        (0..self.config.latent.persons())
            .map(|p| {
                x.chunks_exact(w)
                    .map(|row| {
                        let block = &row[p * D..p * D + D];
                        let mut pose = [Vec3::ZERO; J];
                        for j in 0..J {
                            pose[j] = back.apply(Vec3::from_slice(&block[j * 3..j * 3 + 3]));
                        }
                        pose
                    })
                    .collect()
            })
            .collect()
    }

    /// Saves the weights, config, preset, statistics and latent std into `dir`
    /// (`model.safetensors` written atomically, plus a readable `config.json`).
    pub fn save(&self, dir: &Path) -> Result<(), String> {
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("{}: cannot create: {e}", dir.display()))?;
        let params = named_params(self, "");
        let config = self.model_config();
        checkpoint::save_model(
            &dir.join(MODEL_FILE),
            &crate::nn::module::snapshot(&params),
            &config,
        )
        .map_err(|e| e.to_string())?;
        let text =
            serde_json::to_string_pretty(&config).map_err(|e| format!("{}: {e}", dir.display()))?;
        crate::hint::io::write_atomic(&dir.join(CONFIG_FILE), text.as_bytes())
    }

    /// The checkpoint config of this model.
    pub fn model_config(&self) -> ModelConfig {
        let meta = VaeMeta {
            config: self.config,
            latent_std: self.latent_std,
            bone_lengths: self.bone_lengths.map(|b| b.to_vec()),
        };
        let mut normalisation = BTreeMap::new();
        normalisation.insert("motion".to_string(), self.stats.clone());
        ModelConfig {
            architecture: ARCHITECTURE.to_string(),
            preset: self.preset.clone(),
            hyperparameters: serde_json::to_value(meta).expect("VAE config serialises"),
            normalisation,
        }
    }

    /// Rebuilds a model from a checkpoint config (weights freshly initialised).
    pub fn from_model_config(config: &ModelConfig, what: &Path) -> Result<MotionVae, String> {
        if config.architecture != ARCHITECTURE {
            return Err(format!(
                "{}: architecture {:?} is not a motion VAE ({ARCHITECTURE})",
                what.display(),
                config.architecture
            ));
        }
        let meta: VaeMeta = serde_json::from_value(config.hyperparameters.clone())
            .map_err(|e| format!("{}: bad VAE config: {e}", what.display()))?;
        let c = meta.config;
        if c.layers.is_multiple_of(2)
            || c.heads == 0
            || !c.hidden.is_multiple_of(c.heads)
            || c.feature_dim != D * c.latent.persons()
        {
            return Err(format!("{}: inconsistent VAE sizes {c:?}", what.display()));
        }
        let stats =
            config.normalisation.get("motion").cloned().ok_or_else(|| {
                format!("{}: no `motion` normalisation statistics", what.display())
            })?;
        if stats.mean.len() != c.feature_dim
            || stats.std.len() != c.feature_dim
            || stats.std.iter().any(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err(format!(
                "{}: statistics must hold {} means and positive stds",
                what.display(),
                c.feature_dim
            ));
        }
        let mut m = MotionVae::new(c, &config.preset, stats, 0);
        m.latent_std = meta.latent_std;
        if let Some(b) = meta.bone_lengths {
            let lengths: [f32; J] = b.as_slice().try_into().map_err(|_| {
                format!(
                    "{}: bone_lengths holds {} numbers, expected {J}",
                    what.display(),
                    b.len()
                )
            })?;
            if lengths.iter().any(|l| !(l.is_finite() && *l >= 0.0)) {
                return Err(format!(
                    "{}: bone_lengths must be finite and non-negative",
                    what.display()
                ));
            }
            m.bone_lengths = Some(lengths);
        }
        Ok(m)
    }

    /// Loads a model folder written by [`MotionVae::save`].
    pub fn load(dir: &Path) -> Result<MotionVae, String> {
        let path = dir.join(MODEL_FILE);
        let ck = checkpoint::load(&path).map_err(|e| e.to_string())?;
        let m = MotionVae::from_model_config(&ck.config, &path)?;
        let params = named_params(&m, "");
        ck.expect_params(&shapes(&params))
            .map_err(|e| e.to_string())?;
        crate::nn::module::assign(&params, &ck.params);
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::no_grad;

    fn unit_stats(w: usize) -> NormStats {
        NormStats {
            mean: vec![0.0; w],
            std: vec![1.0; w],
        }
    }

    #[test]
    fn shapes_clamp_and_parameter_counts() {
        let cfg = VaeConfig::preset("tiny", LatentSpace::Canonical).unwrap();
        let m = MotionVae::new(cfg, "tiny", unit_stats(D), 1);
        let h = Var::constant(Tensor::randn(&[3, H, D], 2));
        let f = Var::constant(Tensor::randn(&[3, K, D], 3));
        let (z, mu, lv) = no_grad(|| m.encode_sample(&Ctx::eval(), &h, &f, 4));
        assert_eq!(mu.shape(), [3, 16]);
        assert_eq!(z.shape(), [3, 16]);
        assert!(lv.value().data().iter().all(|v| v.abs() <= LOGVAR_CLAMP));
        let out = no_grad(|| m.decode(&Ctx::eval(), &z, &h));
        assert_eq!(out.shape(), [3, K, D]);
        // The small preset's documented size.
        let small = VaeConfig::preset("small", LatentSpace::Canonical).unwrap();
        let n = MotionVae::new(small, "small", unit_stats(D), 1).num_params();
        // 2 skip transformers of 3 post-norm layers (132,480 each) and one 2C→C skip
        // projection, plus the frame embedding, tokens, positions and projections.
        assert_eq!(n, 967_430, "small CLS parameter count");
    }

    #[test]
    fn decoder_ignores_future_and_encoder_sees_it() {
        let cfg = VaeConfig::preset("tiny", LatentSpace::Canonical).unwrap();
        let m = MotionVae::new(cfg, "tiny", unit_stats(D), 5);
        let h = Var::constant(Tensor::randn(&[2, H, D], 6));
        let f1 = Var::constant(Tensor::randn(&[2, K, D], 7));
        let f2 = Var::constant(Tensor::randn(&[2, K, D], 8));
        let (a, _) = no_grad(|| m.encode(&Ctx::eval(), &h, &f1));
        let (b, _) = no_grad(|| m.encode(&Ctx::eval(), &h, &f2));
        assert_ne!(a.value().data(), b.value().data());
    }
}
