//! The HINT method: motion data, canonical space, text, VAE, denoiser, training, generation.

pub mod text;
