//! The HINT method: motion data, canonical space, text, VAE, denoiser, training, generation.

pub mod canonical;
pub mod conditions;
pub mod data_cli;
pub mod dataset;
pub mod denoiser;
pub mod diffusion;
pub mod features;
pub mod interaction_losses;
pub mod io;
pub mod retarget;
pub mod rotations;
pub mod skeleton;
pub mod text;
