//! Stage II checkpoints and the run log of `hint train diffusion`.
//!
//! `OUT/train.safetensors` holds the weights, the AdamW moments, the RNG state, the
//! step, the denoiser config and the schedule length; `OUT/model/` the weights alone
//! for `hint generate`. Both are written atomically (temporary file beside the target,
//! then rename), so a crash or a failed write leaves the previous checkpoint intact.
//! A resume is refused when the checkpoint was written with another config (preset,
//! `--without`, VAE latent width) or another `--steps` (the learning-rate and history
//! schedules span it): continuing would silently train a different run.

use crate::autograd::Var;
use crate::hint::denoiser::{Denoiser, DenoiserConfig, ARCHITECTURE};
use crate::nn::checkpoint::{self, ModelConfig, TrainingState};
use crate::nn::module::{assign, shapes, snapshot};
use crate::nn::optim::AdamW;
use crate::tensor::SeededRng;
use std::path::Path;

/// The training checkpoint's file name inside `OUT`.
pub const TRAIN_FILE: &str = "train.safetensors";

/// What a checkpoint must match to be resumed.
#[derive(Clone, Copy, Debug)]
pub struct RunIdentity<'a> {
    /// `--preset`.
    pub preset: &'a str,
    /// The full denoiser config (sizes, switches, latent width).
    pub config: DenoiserConfig,
    /// `--steps`: the length the schedules span.
    pub total_steps: u64,
    /// The frozen VAE's folder (canonical path).
    pub vae_dir: &'a Path,
}

/// Sizes and switched-off conditions of a denoiser config, for messages.
fn describe(c: &DenoiserConfig) -> String {
    let w = c.switches;
    let names = [
        "history", "step", "partners", "words", "position", "command",
    ];
    let on = [
        w.history,
        w.step_index,
        w.partners,
        w.words,
        w.position,
        w.command,
    ];
    let off: Vec<&str> = names
        .iter()
        .zip(on)
        .filter(|p| !p.1)
        .map(|p| *p.0)
        .collect();
    let conditions = if off.is_empty() {
        "all conditions".to_string()
    } else {
        format!("--without {}", off.join(","))
    };
    format!(
        "d {}, {} blocks, {} heads, ff {}, d_z {}, {} steps, {conditions}",
        c.hidden, c.blocks, c.heads, c.ff, c.latent_dim, c.diffusion_steps
    )
}

/// Writes `OUT/train.safetensors` and `OUT/model/` for the state after `step` steps.
pub fn save(
    out: &Path,
    model: &Denoiser,
    id: &RunIdentity,
    step: u64,
    rng: &SeededRng,
    opt: &AdamW,
) -> Result<(), String> {
    let state = TrainingState {
        step,
        rng_state: rng.state(),
        optimizer: opt.clone(),
        ema: None,
        extra: serde_json::json!({"total_steps": id.total_steps}),
    };
    let vae = id.vae_dir.to_string_lossy();
    let config = ModelConfig {
        architecture: ARCHITECTURE.into(),
        preset: id.preset.to_string(),
        hyperparameters: serde_json::json!({"config": id.config, "vae": vae}),
        normalisation: Default::default(),
    };
    let params = crate::nn::module::named_params(model, "");
    checkpoint::save_training(&out.join(TRAIN_FILE), &snapshot(&params), &config, &state)
        .map_err(|e| e.to_string())?;
    model.save(&out.join("model"), id.preset, &vae)
}

/// Loads `ckpt` into `params` after checking it belongs to the run `id`; returns the
/// optimiser, RNG and step to continue from.
pub fn resume(
    ckpt: &Path,
    params: &[(String, Var)],
    id: &RunIdentity,
) -> Result<(AdamW, SeededRng, u64), String> {
    let ck = checkpoint::load(ckpt).map_err(|e| e.to_string())?;
    let what = ckpt.display();
    if ck.config.architecture != ARCHITECTURE {
        return Err(format!(
            "{what}: architecture {:?} is not a Stage II denoiser ({ARCHITECTURE})",
            ck.config.architecture
        ));
    }
    let saved: DenoiserConfig = serde_json::from_value(ck.config.hyperparameters["config"].clone())
        .map_err(|e| format!("{what}: no readable denoiser config: {e}"))?;
    if saved != id.config {
        return Err(format!(
            "{what}: written by a run with --preset {:?} ({}); this run asks for --preset {:?} \
             ({}): resume with the same --preset and --without, or choose another --out",
            ck.config.preset,
            describe(&saved),
            id.preset,
            describe(&id.config)
        ));
    }
    let tr = ck
        .training
        .as_ref()
        .ok_or_else(|| format!("{what}: not a training checkpoint (no optimiser state)"))?;
    let total = tr.extra.get("total_steps").and_then(|v| v.as_u64());
    if total != Some(id.total_steps) {
        return Err(format!(
            "{what}: its learning-rate and history schedules span {} steps, this run asks for \
             --steps {}; resume with the same --steps",
            total.map_or("an unknown number of".into(), |t| t.to_string()),
            id.total_steps
        ));
    }
    let saved_vae = ck.config.hyperparameters["vae"].as_str().unwrap_or("");
    if saved_vae != id.vae_dir.to_string_lossy() {
        // A moved or copied VAE folder is legitimate; a different VAE is not, but the
        // path alone cannot tell them apart.
        eprintln!(
            "warning: {what} was trained on the VAE at {saved_vae:?}, this run loads {}",
            id.vae_dir.display()
        );
    }
    ck.expect_params(&shapes(params))
        .map_err(|e| e.to_string())?;
    assign(params, &ck.params);
    Ok((
        tr.optimizer.clone(),
        SeededRng::from_state(tr.rng_state),
        tr.step,
    ))
}

/// Opens `OUT/log.jsonl` for appending: a fresh run starts it empty; a resumed one keeps
/// the lines up to the checkpoint's step (a crashed run may have logged past it).
pub fn open_log(path: &Path, resumed_step: Option<u64>) -> Result<std::fs::File, String> {
    let keep = match resumed_step {
        None => String::new(),
        Some(step) => match std::fs::read_to_string(path) {
            Ok(text) => text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v["step"].as_u64())
                        .is_some_and(|s| s <= step)
                })
                .map(|l| format!("{l}\n"))
                .collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(format!("{}: cannot read: {e}", path.display())),
        },
    };
    crate::hint::io::write_atomic(path, keep.as_bytes())?;
    std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(|e| format!("{}: cannot open: {e}", path.display()))
}
