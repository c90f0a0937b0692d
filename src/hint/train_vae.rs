//! Stage I training of the motion VAE (paper §3.4, App. B.2; DART's recipe,
//! METHOD-NOTES §1.4): `hint train vae`.
//!
//! Every optimiser step trains on one window of B runs of `run_len` consecutive
//! scene windows (window w + 1 starts K frames after window w, so its history is the
//! end of window w). CLS trains on every person's window of each scene (2B windows a
//! step for pairs), JMLS on one joint window per scene (B windows). With the
//! three-phase [`HistorySchedule`] a window's history is, with the phase's probability,
//! the re-canonicalised end of the model's own detached prediction of the previous
//! window ([`next_history`]); the target future stays the ground truth.
//!
//! AdamW (weight decay 0.01), learning rate linearly decayed to zero, global grad-norm
//! clipping at 1, EMA of the weights (what is saved and validated). Everything random
//! (run choice, mirror and person-swap augmentation, history mixing, dropout masks,
//! reparameterisation noise) comes from one seeded generator whose state is in the
//! training checkpoint, which is written at run boundaries, so `--resume` continues
//! bit for bit.
//!
//! Output folder: `model/` (EMA weights, [`MotionVae::save`]), `train.safetensors`
//! (training checkpoint), `log.jsonl` (one line per validation).

use crate::autograd::{no_grad, Var};
use crate::hint::canonical::{SceneWindow, H, K};
use crate::hint::dataset::{load_split, Clip, MotionSource, Split};
use crate::hint::eval_vae::{reconstruct, window_metrics};
use crate::hint::history_schedule::{next_history, HistorySchedule};
use crate::hint::skeleton::Scene;
use crate::hint::vae::{
    denormalize_rows, normalize_rows, stack_windows, vae_windows, window_stats, LatentSpace,
    MotionVae, VaeConfig, VaeWindow,
};
use crate::hint::vae_loss::{vae_loss, LossWeights};
use crate::nn::checkpoint::{self, TrainingState};
use crate::nn::ema::Ema;
use crate::nn::module::{adamw_step, assign, ema_update, named_params, snapshot, take_grads, Ctx};
use crate::nn::optim::{clip_grad_norm_named, AdamW, AdamWConfig};
use crate::nn::schedule::LrSchedule;
use crate::tensor::SeededRng;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::PathBuf;

/// Training-checkpoint file inside the output folder.
pub const TRAIN_FILE: &str = "train.safetensors";

// The command line lives in its own file; `hint::hint::train_vae::{run, TrainCommand}` stay valid.
pub use crate::hint::train_vae_cli::{run, TrainCommand, TrainVaeArgs};

/// Everything a training run is configured by.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// Preset name.
    pub preset: String,
    /// Model sizes (from the preset).
    pub config: VaeConfig,
    /// Optimiser steps.
    pub steps: u64,
    /// Scenes per step.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// EMA decay.
    pub ema_decay: f64,
    /// Windows per run.
    pub run_len: usize,
    /// Validation interval.
    pub val_every: u64,
    /// Checkpoint interval.
    pub ckpt_every: u64,
    /// Seed.
    pub seed: u64,
    /// Output folder.
    pub out: PathBuf,
    /// Resume from the output folder's checkpoint.
    pub resume: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Loss weights.
    pub weights: LossWeights,
    /// Stop early after this many steps (a multiple of `run_len`), checkpointed.
    pub stop_at: Option<u64>,
}

/// One dataset's clips by split.
pub struct DataSplits {
    /// Folder name (reported per dataset).
    pub name: String,
    /// Training clips.
    pub train: Vec<Clip>,
    /// Validation clips.
    pub val: Vec<Clip>,
    /// Test clips.
    pub test: Vec<Clip>,
}

/// Loads the train/val/test clips of every folder.
pub fn load_datasets(paths: &[PathBuf]) -> Result<Vec<DataSplits>, String> {
    let mut out = Vec::new();
    for p in paths {
        let src = MotionSource::open(p)?;
        let name = p.file_name().map_or_else(
            || p.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        out.push(DataSplits {
            name,
            train: load_split(&src, Split::Train)?,
            val: load_split(&src, Split::Val)?,
            test: load_split(&src, Split::Test)?,
        });
    }
    Ok(out)
}

/// What a finished run reports.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainReport {
    /// Steps completed.
    pub steps: u64,
    /// Mean reconstruction loss of the first 50 steps (or fewer).
    pub first_rec: f32,
    /// Mean reconstruction loss of the last 50 steps.
    pub last_rec: f32,
    /// Final validation reconstruction loss (EMA weights, ground-truth history).
    pub val_rec: f32,
    /// Final validation MPJPE, metres.
    pub val_mpjpe: f32,
    /// The latent std stored with the model.
    pub latent_std: f32,
    /// Trainable parameters.
    pub params: usize,
}

/// Trainer counters stored in the checkpoint next to the nn training state.
#[derive(Serialize, Deserialize)]
struct Extra {
    total_steps: u64,
    latent: LatentSpace,
    rec_history: Vec<f32>,
}

/// Runs of `run_len` consecutive windows over clips, drawn from the trainer's generator
/// (so the draw order is part of the checkpointed state). Only the frames a run needs
/// are copied before augmenting.
struct RunSampler {
    clips: Vec<Clip>,
    runs: Vec<(usize, usize)>,
    run_len: usize,
}

impl RunSampler {
    fn new(clips: Vec<Clip>, run_len: usize) -> Result<RunSampler, String> {
        let runs = crate::hint::dataset::run_starts(&clips, run_len);
        if runs.is_empty() {
            return Err(format!(
                "no training clip is long enough for {run_len} consecutive windows ({} frames)",
                H + K * run_len + 1
            ));
        }
        Ok(RunSampler {
            clips,
            runs,
            run_len,
        })
    }

    fn draw(&self, rng: &mut SeededRng) -> Vec<SceneWindow> {
        let (c, w0) = self.runs[rng.below(self.runs.len())];
        let clip = &self.clips[c];
        let (a, b) = (w0 * K, (w0 + self.run_len) * K + H + 1);
        let scene = Scene {
            id: clip.scene.id.clone(),
            persons: clip
                .scene
                .persons
                .iter()
                .map(|p| {
                    crate::hint::skeleton::PersonMotion::from_positions(p.positions[a..b].to_vec())
                })
                .collect(),
            fps: clip.scene.fps,
            captions: Vec::new(),
        };
        let mut sub = Clip {
            scene,
            rotations: clip.rotations.iter().map(|r| r[a..b].to_vec()).collect(),
        };
        if rng.below(2) == 1 {
            sub = sub.mirrored();
        }
        if rng.below(2) == 1 && sub.scene.persons.len() == 2 {
            sub = sub.reordered(&[1, 0]);
        }
        (0..self.run_len).map(|k| sub.window(k * K)).collect()
    }
}

/// Ground-truth validation windows: every window of every validation clip, evenly
/// thinned to at most `cap`.
pub fn validation_windows(clips: &[Clip], latent: LatentSpace, cap: usize) -> Vec<VaeWindow> {
    let all: Vec<VaeWindow> = clips
        .iter()
        .flat_map(|c| {
            c.window_starts()
                .into_iter()
                .flat_map(move |s| vae_windows(&c.window(s), latent))
        })
        .collect();
    if all.len() <= cap {
        return all;
    }
    (0..cap).map(|i| all[i * all.len() / cap].clone()).collect()
}

/// Trains a VAE on the datasets' train splits (module docs).
pub fn train(opts: &TrainOptions, datasets: &[DataSplits]) -> Result<TrainReport, String> {
    let latent = opts.config.latent;
    let train_clips: Vec<Clip> = datasets.iter().flat_map(|d| d.train.clone()).collect();
    let val_clips: Vec<Clip> = datasets.iter().flat_map(|d| d.val.clone()).collect();
    if train_clips.is_empty() {
        return Err("no training clips in the given data folders".into());
    }
    std::fs::create_dir_all(&opts.out)
        .map_err(|e| format!("{}: cannot create: {e}", opts.out.display()))?;
    let ckpt_path = opts.out.join(TRAIN_FILE);
    let resume = opts.resume && ckpt_path.is_file();
    let (model, mut state, mut rec_history) = if resume {
        let ck = checkpoint::load(&ckpt_path).map_err(|e| e.to_string())?;
        let m = MotionVae::from_model_config(&ck.config, &ckpt_path)?;
        if m.config != opts.config || m.preset != opts.preset {
            return Err(format!(
                "{}: checkpoint is {} {:?}, not --preset {} --latent {}",
                ckpt_path.display(),
                m.preset,
                m.config,
                opts.preset,
                latent.name()
            ));
        }
        let params = named_params(&m, "");
        ck.expect_params(&crate::nn::module::shapes(&params))
            .map_err(|e| e.to_string())?;
        assign(&params, &ck.params);
        let tr = ck
            .training
            .ok_or_else(|| format!("{}: not a training checkpoint", ckpt_path.display()))?;
        let extra: Extra = serde_json::from_value(tr.extra.clone())
            .map_err(|e| format!("{}: bad trainer state: {e}", ckpt_path.display()))?;
        if extra.total_steps != opts.steps {
            return Err(format!(
                "{}: the run was started with --steps {}, not {}",
                ckpt_path.display(),
                extra.total_steps,
                opts.steps
            ));
        }
        (m, tr, extra.rec_history)
    } else {
        let stats = window_stats(&train_clips, latent);
        let mut m = MotionVae::new(opts.config, &opts.preset, stats, opts.seed);
        m.set_bone_lengths(crate::hint::dataset::median_bone_lengths(&train_clips));
        let params = named_params(&m, "");
        let tr = TrainingState {
            step: 0,
            rng_state: SeededRng::new(opts.seed ^ 0x005e_ed0f_5a3e).state(),
            optimizer: AdamW::new(AdamWConfig::default()),
            ema: Some(Ema::new(opts.ema_decay, &snapshot(&params))),
            extra: serde_json::Value::Null,
        };
        (m, tr, Vec::new())
    };
    let params = named_params(&model, "");
    let sampler = RunSampler::new(train_clips.clone(), opts.run_len)?;
    let val = validation_windows(&val_clips, latent, 512);
    let lr = LrSchedule::LinearToZero {
        lr: opts.lr,
        total_steps: opts.steps,
    };
    let sched = HistorySchedule::dart_vae(opts.steps);
    let mut rng = SeededRng::from_state(state.rng_state);
    // A fresh run always has an EMA; a resumed checkpoint written by another trainer
    // (or edited) may not, and that is the user's file, so it is an error, not a panic.
    let mut ema = state.ema.take().ok_or_else(|| {
        format!(
            "{}: training checkpoint has no EMA weights (was it written by `hint train vae`?)",
            opts.out.join(TRAIN_FILE).display()
        )
    })?;
    let width = opts.config.feature_dim;
    let bar = progress_bar(opts, state.step);
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(opts.out.join("log.jsonl"))
        .map_err(|e| format!("{}: cannot open log: {e}", opts.out.display()))?;
    let mut last_ckpt = state.step;
    let (mut val_rec, mut val_mpjpe) = (f32::NAN, f32::NAN);
    let mut step = state.step;
    let stop = opts.stop_at.unwrap_or(opts.steps).min(opts.steps);
    while step < stop {
        // One batch of runs; `prev` holds each window's last history and prediction.
        let runs: Vec<Vec<SceneWindow>> = (0..opts.batch).map(|_| sampler.draw(&mut rng)).collect();
        let mut prev: Option<Vec<(Vec<f32>, Vec<f32>)>> = None;
        for k in 0..opts.run_len {
            if step >= stop {
                break;
            }
            let mut items: Vec<VaeWindow> = runs
                .iter()
                .flat_map(|r| vae_windows(&r[k], latent))
                .collect();
            let use_pred = sched.draw(step, items.len(), &mut rng);
            if let Some(p) = &prev {
                for ((item, (h, f)), &u) in items.iter_mut().zip(p).zip(&use_pred) {
                    if u {
                        item.history = next_history(h, f, width).1;
                    }
                }
            }
            let refs: Vec<&VaeWindow> = items.iter().collect();
            let (ht, ft) = stack_windows(&model.stats, &refs);
            let (hv, fv) = (Var::constant(ht), Var::constant(ft));
            let ctx = Ctx::train(rng.next_u64_raw());
            let (z, mu, logvar) = model.encode_sample(&ctx, &hv, &fv, rng.next_u64_raw());
            let pred = model.decode(&ctx, &z, &hv);
            let loss = vae_loss(&pred, &fv, &hv, &mu, &logvar, &model.stats, opts.weights);
            let mut pf = pred.value().as_ref().clone().into_vec();
            let mut grads = loss.total.backward();
            let mut g = take_grads(&params, &mut grads);
            let gnorm = clip_grad_norm_named(&mut g, 1.0);
            adamw_step(&mut state.optimizer, lr.lr(step), &params, &g);
            ema_update(&mut ema, &params);
            step += 1;
            rec_history.push(loss.rec);
            denormalize_rows(&model.stats, &mut pf);
            let per = K * width;
            prev = Some(
                items
                    .iter()
                    .zip(pf.chunks_exact(per))
                    .map(|(it, f)| (it.history.clone(), f.to_vec()))
                    .collect(),
            );
            bar.set_message(format!(
                "rec {:.4} kl {:.2} cons {:.2e} bone {:.1e} |g| {:.2} p_pred {:.2} val {:.4}/{:.3}m",
                loss.rec,
                loss.kl,
                loss.consistency,
                loss.bone,
                gnorm,
                sched.predicted_probability(step - 1),
                val_rec,
                val_mpjpe
            ));
            bar.inc(1);
            if step % opts.val_every == 0 || step == opts.steps {
                (val_rec, val_mpjpe) = validate(&model, &params, &ema, &val);
                let line = serde_json::json!({
                    "step": step, "rec": loss.rec, "kl": loss.kl, "consistency": loss.consistency,
                    "bone": loss.bone, "val_rec": val_rec, "val_mpjpe_m": val_mpjpe, "lr": lr.lr(step - 1),
                });
                writeln!(log, "{line}").map_err(|e| format!("log.jsonl: {e}"))?;
            }
        }
        if step - last_ckpt >= opts.ckpt_every || step == stop {
            save_training(
                &model,
                &params,
                &state,
                &ema,
                &rng,
                step,
                opts,
                latent,
                &rec_history,
            )?;
            last_ckpt = step;
        }
    }
    crate::hint::progress::finish(bar);
    // Save the EMA weights with the measured latent scale.
    let live = snapshot(&params);
    assign(&params, ema.shadow());
    let mut model = model;
    let probe = validation_windows(&train_clips, latent, 512);
    model.set_latent_std(latent_std(&model, &probe, opts.seed));
    model.save(&opts.out.join("model"))?;
    if val.is_empty() {
        (val_rec, val_mpjpe) = (f32::NAN, f32::NAN);
    } else {
        (val_rec, val_mpjpe) = val_metrics(&model, &val);
    }
    assign(&params, &live);
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len().max(1) as f32;
    let n = rec_history.len().min(50);
    Ok(TrainReport {
        steps: step,
        first_rec: mean(&rec_history[..n]),
        last_rec: mean(&rec_history[rec_history.len() - n..]),
        val_rec,
        val_mpjpe,
        latent_std: model.latent_std(),
        params: model.num_params(),
    })
}

fn progress_bar(opts: &TrainOptions, start: u64) -> indicatif::ProgressBar {
    if !opts.progress {
        return indicatif::ProgressBar::hidden();
    }
    crate::hint::progress::bar(opts.steps, start, "steps")
}

#[allow(clippy::too_many_arguments)]
fn save_training(
    model: &MotionVae,
    params: &[(String, Var)],
    state: &TrainingState,
    ema: &Ema,
    rng: &SeededRng,
    step: u64,
    opts: &TrainOptions,
    latent: LatentSpace,
    rec_history: &[f32],
) -> Result<(), String> {
    let extra = Extra {
        total_steps: opts.steps,
        latent,
        rec_history: rec_history.to_vec(),
    };
    let tr = TrainingState {
        step,
        rng_state: rng.state(),
        optimizer: state.optimizer.clone(),
        ema: Some(ema.clone()),
        extra: serde_json::to_value(extra).expect("trainer state serialises"),
    };
    checkpoint::save_training(
        &opts.out.join(TRAIN_FILE),
        &snapshot(params),
        &model.model_config(),
        &tr,
    )
    .map_err(|e| e.to_string())
}

/// Validation with the EMA weights swapped in, then the live weights restored.
fn validate(
    model: &MotionVae,
    params: &[(String, Var)],
    ema: &Ema,
    val: &[VaeWindow],
) -> (f32, f32) {
    if val.is_empty() {
        return (f32::NAN, f32::NAN);
    }
    let live = snapshot(params);
    assign(params, ema.shadow());
    let r = val_metrics(model, val);
    assign(params, &live);
    r
}

/// Reconstruction Huber loss (normalised) and MPJPE (metres) of ground-truth windows.
fn val_metrics(model: &MotionVae, val: &[VaeWindow]) -> (f32, f32) {
    let preds = reconstruct(model, val);
    let mut rec = 0.0f64;
    let mut n = 0usize;
    let mut mpjpe = 0.0f64;
    for (w, p) in val.iter().zip(&preds) {
        let mut t = w.future.clone();
        normalize_rows(&model.stats, &mut t);
        for (a, b) in p.iter().zip(&t) {
            let d = (a - b).abs();
            rec += if d <= 1.0 { 0.5 * d * d } else { d - 0.5 } as f64;
        }
        n += t.len();
        mpjpe += window_metrics(model, w, p).mpjpe.iter().sum::<f64>() / w.persons.len() as f64;
    }
    (
        (rec / n.max(1) as f64) as f32,
        (mpjpe / val.len() as f64) as f32,
    )
}

/// DART's latent scale: the std (around the scalar mean) of all entries of sampled
/// latents of `windows` (eval mode, ground-truth histories).
pub fn latent_std(model: &MotionVae, windows: &[VaeWindow], seed: u64) -> f32 {
    let refs: Vec<&VaeWindow> = windows.iter().collect();
    let mut all = Vec::new();
    for (i, chunk) in refs.chunks(64).enumerate() {
        let (h, f) = stack_windows(&model.stats, chunk);
        let z = no_grad(|| {
            model
                .encode_sample(
                    &Ctx::eval(),
                    &Var::constant(h),
                    &Var::constant(f),
                    seed + i as u64,
                )
                .0
        });
        all.extend_from_slice(z.value().data());
    }
    let n = all.len().max(1) as f64;
    let m = all.iter().map(|&v| v as f64).sum::<f64>() / n;
    let v = all.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n;
    (v.sqrt() as f32).max(1e-6)
}
