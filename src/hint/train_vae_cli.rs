//! The `hint train vae` command line: its arguments, their checks, and the handler that
//! loads the datasets and runs [`crate::hint::train_vae::train`].

use crate::hint::train_vae::{load_datasets, train, TrainOptions};
use crate::hint::vae::{LatentSpace, VaeConfig};
use crate::hint::vae_loss::LossWeights;
use clap::{Args, Subcommand};
use std::path::PathBuf;

/// `hint train …`.
#[derive(Subcommand)]
pub enum TrainCommand {
    /// Train the motion VAE (Stage I): CLS (`--latent canonical`) or the JMLS baseline.
    Vae(TrainVaeArgs),
    /// Train the interaction-aware denoiser (Stage II) on a frozen VAE.
    Diffusion(crate::hint::train_diffusion_cli::TrainDiffusionArgs),
}

/// Runs a `hint train` command.
pub fn run(cmd: TrainCommand) -> Result<(), String> {
    match cmd {
        TrainCommand::Diffusion(a) => crate::hint::train_diffusion_cli::run(a),
        TrainCommand::Vae(a) => {
            let datasets = load_datasets(&a.data)?;
            let opts = a.options()?;
            let report = train(&opts, &datasets)?;
            println!(
                "trained {} steps; val rec {:.4}, val MPJPE {:.4} m; model in {}",
                report.steps,
                report.val_rec,
                report.val_mpjpe,
                opts.out.join("model").display()
            );
            Ok(())
        }
    }
}

/// `hint train vae` arguments.
#[derive(Args, Debug)]
pub struct TrainVaeArgs {
    /// Data folders (InterHuman layout or BVH pairs), repeatable; each is one dataset.
    #[arg(long, num_args = 1.., default_values = ["../shared/data/cmu-salsa", "../shared/data/cmu-interaction"])]
    pub data: Vec<PathBuf>,
    /// Size preset: paper, small, tiny.
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Optimiser steps.
    #[arg(long, default_value_t = 2000)]
    pub steps: u64,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Latent space: canonical (CLS) or joint (JMLS baseline).
    #[arg(long, default_value = "canonical")]
    pub latent: String,
    /// Continue from `OUT/train.safetensors`.
    #[arg(long)]
    pub resume: bool,
    /// Scenes per step.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Peak learning rate (decays linearly to zero).
    #[arg(long, default_value_t = 5e-4)]
    pub lr: f64,
    /// EMA decay of the saved weights.
    #[arg(long, default_value_t = 0.99)]
    pub ema_decay: f64,
    /// Consecutive windows per run (scheduled history needs >= 2).
    #[arg(long, default_value_t = 4)]
    pub run_len: usize,
    /// Validate every this many steps.
    #[arg(long, default_value_t = 250)]
    pub val_every: u64,
    /// Write the training checkpoint at the first run boundary after this many steps.
    #[arg(long, default_value_t = 200)]
    pub ckpt_every: u64,
    /// Random seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop (after checkpointing) once this many steps are done, for time-boxed
    /// sessions; continue later with `--resume`. Must be a multiple of `--run-len`.
    #[arg(long)]
    pub stop_at: Option<u64>,
}

impl TrainVaeArgs {
    /// Checks the arguments.
    pub fn options(&self) -> Result<TrainOptions, String> {
        let latent = LatentSpace::parse(&self.latent)?;
        let config = VaeConfig::preset(&self.preset, latent)?;
        if self.steps == 0 || self.batch == 0 || self.run_len == 0 {
            return Err("--steps, --batch and --run-len must be positive".into());
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(format!("--lr {}: must be a positive number", self.lr));
        }
        if !(0.0..1.0).contains(&self.ema_decay) {
            return Err(format!("--ema-decay {}: must be in [0, 1)", self.ema_decay));
        }
        if self.stop_at.is_some_and(|s| s % self.run_len as u64 != 0) {
            return Err(format!(
                "--stop-at must be a multiple of --run-len {} (checkpoints sit at run boundaries)",
                self.run_len
            ));
        }
        Ok(TrainOptions {
            stop_at: self.stop_at,
            preset: self.preset.clone(),
            config,
            steps: self.steps,
            batch: self.batch,
            lr: self.lr,
            ema_decay: self.ema_decay,
            run_len: self.run_len,
            val_every: self.val_every.max(1),
            ckpt_every: self.ckpt_every.max(1),
            seed: self.seed,
            out: self.out.clone(),
            resume: self.resume,
            progress: true,
            weights: LossWeights::default(),
        })
    }
}
