//! The HINT method: motion data, canonical space, text, VAE, denoiser, training, generation.

pub mod canonical;
pub mod data_cli;
pub mod dataset;
pub mod features;
pub mod io;
pub mod retarget;
pub mod rotations;
pub mod skeleton;
pub mod text;
