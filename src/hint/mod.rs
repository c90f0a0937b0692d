//! The HINT method: motion data, canonical space, text, VAE, denoiser, training, generation.

pub mod canonical;
pub mod conditions;
pub mod data_cli;
pub mod dataset;
pub mod denoiser;
pub mod diffusion;
pub mod eval_vae;
pub mod export;
pub mod features;
pub mod generate;
pub mod generate_cli;
pub mod history_schedule;
pub mod interaction_losses;
pub mod io;
pub mod retarget;
pub mod rotations;
pub mod skeleton;
pub mod text;
pub mod train_diffusion;
pub mod train_diffusion_cli;
pub mod train_vae;
pub mod train_vae_cli;
pub mod vae;
pub mod vae_loss;
pub mod vae_window;
pub mod viewer;
