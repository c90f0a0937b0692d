//! The HINT method: motion data, canonical space, text, VAE, denoiser, training, generation.

pub mod canonical;
pub mod data_cli;
pub mod dataset;
pub mod eval_vae;
pub mod features;
pub mod history_schedule;
pub mod io;
pub mod retarget;
pub mod rotations;
pub mod skeleton;
pub mod text;
pub mod train_vae;
pub mod train_vae_cli;
pub mod vae;
pub mod vae_loss;
pub mod vae_window;
