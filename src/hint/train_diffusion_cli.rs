//! `hint train diffusion`: Stage II on real data with the frozen motion VAE
//! (the step and the scheduled history are in [`crate::hint::train_diffusion`]).
//!
//! Runs of `--run-len` consecutive scene windows are drawn from the train split (mirror
//! augmentation with probability ½, random person order, a random caption of the clip).
//! AdamW (PyTorch defaults), learning rate linearly decayed to zero, global grad-norm
//! clipping at 1. The three phases of [`HistorySchedule::thirds`] (Table B-3's equal
//! stages) scale to `--steps`. Every `--val-every` steps the denoising and decoded
//! reconstruction losses on fixed validation windows (ground-truth history, fixed seeds)
//! go to `log.jsonl`. At run boundaries every `--ckpt-every` steps the model (`model/`)
//! and the training state (`train.safetensors`: weights, AdamW moments, RNG, step) are
//! written atomically; `--resume` continues from it bit for bit. No EMA: the short CPU
//! runs this targets are shorter than the 0.999 EMA's horizon.

use crate::hint::conditions::{ConditionSwitches, TextCondition};
use crate::hint::dataset::{load_split, Clip, MotionSource, Split};
use crate::hint::denoiser::{Denoiser, DenoiserConfig};
use crate::hint::diffusion::Diffusion;
use crate::hint::generate::MotionCodec;
use crate::hint::history_schedule::HistorySchedule;
use crate::hint::text::cache::CaptionCache;
use crate::hint::text::TextEncoder;
use crate::hint::train_diffusion::{predicted_histories, step_loss, SceneRows, StepConfig};
use crate::hint::vae::MotionVae;
use crate::nn::checkpoint::{self, TrainingState};
use crate::nn::module::{adamw_step, named_params, snapshot, take_grads, Ctx};
use crate::nn::optim::{clip_grad_norm_named, AdamW, AdamWConfig};
use crate::nn::schedule::LrSchedule;
use crate::tensor::SeededRng;
use clap::Args;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// `hint train diffusion` arguments.
#[derive(Args, Debug)]
pub struct TrainDiffusionArgs {
    /// The Stage I model folder (`hint train vae` output's `model/`).
    #[arg(long)]
    pub vae: PathBuf,
    /// Data folders (InterHuman layout or BVH pairs), repeatable.
    #[arg(long, num_args = 1.., default_values = ["../shared/data/cmu-salsa", "../shared/data/cmu-interaction"])]
    pub data: Vec<PathBuf>,
    /// Size preset: paper, small, tiny.
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Optimiser steps (one window of every run per step).
    #[arg(long, default_value_t = 3000)]
    pub steps: u64,
    /// Stop after this many steps (the schedules still span --steps).
    #[arg(long)]
    pub stop_at: Option<u64>,
    /// Runs per batch (each contributes every person of the scene).
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Consecutive windows per run.
    #[arg(long, default_value_t = 4)]
    pub run_len: usize,
    /// Peak learning rate (Table B-3: 1e-4; small models train faster with more).
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f64,
    /// Conditions to switch off (Table 2): history,step,partners,words,position,command.
    #[arg(long, default_value = "")]
    pub without: String,
    /// Add the skeletal-SDF penetration loss (App. G, λ_pen 0.1).
    #[arg(long)]
    pub penetration: bool,
    /// Validate every N steps.
    #[arg(long, default_value_t = 100)]
    pub val_every: u64,
    /// Checkpoint at the first run boundary after every N steps.
    #[arg(long, default_value_t = 200)]
    pub ckpt_every: u64,
    /// Output folder.
    #[arg(long, default_value = "runs/stage2")]
    pub out: PathBuf,
    /// Continue from `OUT/train.safetensors`.
    #[arg(long)]
    pub resume: bool,
    /// Seed of everything random.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Text-encoder folder (default: HINT_TEXT_ENCODER or the cache).
    #[arg(long)]
    pub text_encoder: Option<PathBuf>,
}

/// Encodes captions once (through the on-disk cache) and keeps them.
pub struct TextTable {
    encoder: TextEncoder,
    cache: CaptionCache,
    table: HashMap<String, Arc<TextCondition>>,
}

impl TextTable {
    /// Opens the encoder and the default cache.
    pub fn open(explicit: Option<&Path>) -> Result<TextTable, String> {
        let encoder = TextEncoder::open(explicit).map_err(|e| e.to_string())?;
        let dir = CaptionCache::default_dir().map_err(|e| e.to_string())?;
        let cache = CaptionCache::open(&dir, encoder.model_sha256()).map_err(|e| e.to_string())?;
        Ok(TextTable {
            encoder,
            cache,
            table: HashMap::new(),
        })
    }

    /// The condition of `text` (an empty caption gives the zero condition).
    pub fn get(&mut self, text: &str) -> Result<Arc<TextCondition>, String> {
        if text.trim().is_empty() {
            return Ok(Arc::new(TextCondition::empty(1)));
        }
        if let Some(t) = self.table.get(text) {
            return Ok(t.clone());
        }
        let enc = self
            .encoder
            .encode_cached(&self.cache, &[text])
            .map_err(|e| e.to_string())?;
        let t = Arc::new(TextCondition::from_encoded(&enc[0]));
        self.table.insert(text.to_string(), t.clone());
        Ok(t)
    }
}

impl MotionCodec for MotionVae {
    fn latent_dim(&self) -> usize {
        self.config.latent_dim
    }
    fn latent_std(&self) -> f32 {
        MotionVae::latent_std(self)
    }
    fn encode(
        &self,
        ctx: &Ctx,
        history: &crate::autograd::Var,
        future: &crate::autograd::Var,
    ) -> (crate::autograd::Var, crate::autograd::Var) {
        MotionVae::encode(self, ctx, history, future)
    }
    fn decode(
        &self,
        ctx: &Ctx,
        z: &crate::autograd::Var,
        history: &crate::autograd::Var,
    ) -> crate::autograd::Var {
        MotionVae::decode(self, ctx, z, history)
    }
    fn stats(&self) -> (&[f32], &[f32]) {
        (&self.stats.mean, &self.stats.std)
    }
    fn rest_bones(&self) -> Option<[f32; crate::hint::skeleton::J]> {
        self.bone_lengths()
    }
}

/// Loads a CLS motion VAE (one person per window) for Stage II.
pub fn load_vae(dir: &Path) -> Result<MotionVae, String> {
    let vae = MotionVae::load(dir)?;
    if vae.config.feature_dim != crate::hint::features::D {
        return Err(format!(
            "{}: a {}-wide (joint-space) VAE; HINT's diffusion needs the canonical (CLS) one",
            dir.display(),
            vae.config.feature_dim
        ));
    }
    Ok(vae)
}

fn load_clips(paths: &[PathBuf], split: Split) -> Result<Vec<Clip>, String> {
    let mut out = Vec::new();
    for p in paths {
        let src = MotionSource::open(p).map_err(|e| format!("--data {}: {e}", p.display()))?;
        out.extend(load_split(&src, split)?);
    }
    Ok(out)
}

/// One run of `len` consecutive windows of an augmented clip.
fn draw_run(
    clips: &[Clip],
    len: usize,
    rng: &mut SeededRng,
    vae: &MotionVae,
    texts: &mut TextTable,
) -> Result<Vec<SceneRows>, String> {
    let fits: Vec<usize> = (0..clips.len())
        .filter(|&c| clips[c].window_starts().len() >= len)
        .collect();
    if fits.is_empty() {
        return Err(format!(
            "no clip is long enough for {len} consecutive windows"
        ));
    }
    let mut clip = clips[fits[rng.below(fits.len())]].clone();
    if rng.below(2) == 1 {
        clip = clip.mirrored();
    }
    let mut order: Vec<usize> = (0..clip.scene.persons.len()).collect();
    rng.shuffle(&mut order);
    clip = clip.reordered(&order);
    let starts = clip.window_starts();
    let first = rng.below(starts.len() - len + 1);
    let caption = if clip.scene.captions.is_empty() {
        String::new()
    } else {
        clip.scene.captions[rng.below(clip.scene.captions.len())].clone()
    };
    let text = texts.get(&caption)?;
    Ok(starts[first..first + len]
        .iter()
        .map(|&s| SceneRows::from_window(&clip.window(s), vae, text.clone(), clip.scene.frames()))
        .collect())
}

/// Runs `hint train diffusion`.
pub fn run(a: TrainDiffusionArgs) -> Result<(), String> {
    let vae = load_vae(&a.vae)?;
    let vae_dir =
        std::fs::canonicalize(&a.vae).map_err(|e| format!("--vae {}: {e}", a.vae.display()))?;
    let mut config = DenoiserConfig::preset(&a.preset, vae.config.latent_dim)?;
    config.switches = ConditionSwitches::without(&a.without)?;
    if a.batch == 0 || a.run_len == 0 || a.steps == 0 {
        return Err("--batch, --run-len and --steps must be positive".into());
    }
    let train = load_clips(&a.data, Split::Train)?;
    let val = load_clips(&a.data, Split::Val)?;
    if train.is_empty() {
        return Err("no training clips in the --data folders".into());
    }
    let mut texts = TextTable::open(a.text_encoder.as_deref())?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| format!("{}: cannot create: {e}", a.out.display()))?;
    let ckpt = a.out.join("train.safetensors");
    let model = Denoiser::new(config, a.seed);
    let params = named_params(&model, "");
    let (mut opt, mut rng, mut step) = if a.resume && ckpt.is_file() {
        let ck = checkpoint::load_into(&ckpt, &params).map_err(|e| e.to_string())?;
        let tr = ck
            .training
            .ok_or_else(|| format!("{}: not a training checkpoint", ckpt.display()))?;
        (tr.optimizer, SeededRng::from_state(tr.rng_state), tr.step)
    } else {
        (
            AdamW::new(AdamWConfig::default()),
            SeededRng::new(a.seed ^ 0xd1ff_5eed),
            0,
        )
    };
    // Fixed validation windows (ground-truth histories), drawn from their own seed.
    let mut vrng = SeededRng::new(12345);
    let val_src = if val.is_empty() { &train } else { &val };
    let val_runs: Vec<SceneRows> = (0..16)
        .map(|_| draw_run(val_src, 1, &mut vrng, &vae, &mut texts).map(|mut r| r.remove(0)))
        .collect::<Result<_, _>>()?;
    let mut cfg = StepConfig::paper(config.diffusion_steps);
    cfg.weights.penetration = a.penetration;
    let diffusion = Diffusion::cosine(config.diffusion_steps);
    let schedule = HistorySchedule::thirds(a.steps);
    let lr = LrSchedule::LinearToZero {
        lr: a.lr,
        total_steps: a.steps,
    };
    let stop = a.stop_at.unwrap_or(a.steps).min(a.steps);
    let bar = indicatif::ProgressBar::new(a.steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} {per_sec} ETA {eta} {msg}",
        )
        .map_err(|e| e.to_string())?,
    );
    bar.set_position(step);
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(a.out.join("log.jsonl"))
        .map_err(|e| format!("{}: cannot open log: {e}", a.out.display()))?;
    let mut last_ckpt = step;
    let mut val_loss = f32::NAN;
    println!(
        "denoiser {} ({} parameters), {} train / {} val clips, VAE {}",
        a.preset,
        model.num_params(),
        train.len(),
        val.len(),
        vae_dir.display()
    );
    while step < stop {
        let mut batch: Vec<Vec<SceneRows>> = (0..a.batch)
            .map(|_| draw_run(&train, a.run_len, &mut rng, &vae, &mut texts))
            .collect::<Result<_, _>>()?;
        for k in 0..a.run_len {
            let scenes: Vec<SceneRows> = batch.iter().map(|r| r[k].clone()).collect();
            let ctx = Ctx::train(rng.next_u64_raw());
            let (loss, nums) = step_loss(&model, &vae, &diffusion, &scenes, &cfg, &ctx, &mut rng);
            let mut grads = loss.backward();
            let mut g = take_grads(&params, &mut grads);
            let gnorm = clip_grad_norm_named(&mut g, 1.0);
            adamw_step(&mut opt, lr.lr(step), &params, &g);
            step += 1;
            if k + 1 < a.run_len {
                let use_pred = schedule.draw(step, scenes.len(), &mut rng);
                let mut next: Vec<SceneRows> = batch.iter().map(|r| r[k + 1].clone()).collect();
                predicted_histories(
                    &model, &vae, &diffusion, &scenes, &mut next, &use_pred, &mut rng,
                );
                for (r, n) in batch.iter_mut().zip(next) {
                    r[k + 1] = n;
                }
            }
            if step % a.val_every == 0 || step == stop {
                let mut vr = SeededRng::new(777);
                let mut vcfg = cfg;
                vcfg.text_drop = 0.0;
                let (_, v) = step_loss(
                    &model,
                    &vae,
                    &diffusion,
                    &val_runs,
                    &vcfg,
                    &Ctx::eval(),
                    &mut vr,
                );
                val_loss = v.denoise;
                let line = serde_json::json!({"step": step, "loss": nums.total, "denoise": nums.denoise,
                    "rec": nums.rec, "interaction": nums.interaction, "val_denoise": v.denoise,
                    "val_rec": v.rec, "lr": lr.lr(step - 1), "p_pred": schedule.predicted_probability(step)});
                writeln!(log, "{line}").map_err(|e| format!("log.jsonl: {e}"))?;
            }
            bar.set_message(format!(
                "loss {:.4} (x0 {:.4} rec {:.4} ia {:.2e}) |g| {:.2} p_pred {:.2} val {:.4}",
                nums.total,
                nums.denoise,
                nums.rec,
                nums.interaction,
                gnorm,
                schedule.predicted_probability(step),
                val_loss
            ));
            bar.set_position(step);
            if step >= stop {
                break;
            }
        }
        if step - last_ckpt >= a.ckpt_every || step >= stop {
            let state = TrainingState {
                step,
                rng_state: rng.state(),
                optimizer: opt.clone(),
                ema: None,
                extra: serde_json::json!({"total_steps": a.steps}),
            };
            let cfgm = crate::nn::checkpoint::ModelConfig {
                architecture: crate::hint::denoiser::ARCHITECTURE.into(),
                preset: a.preset.clone(),
                hyperparameters: serde_json::json!({"config": config, "vae": vae_dir.to_string_lossy()}),
                normalisation: Default::default(),
            };
            checkpoint::save_training(&ckpt, &snapshot(&params), &cfgm, &state)
                .map_err(|e| e.to_string())?;
            model.save(&a.out.join("model"), &a.preset, &vae_dir.to_string_lossy())?;
            last_ckpt = step;
        }
    }
    bar.finish();
    println!(
        "trained {step} steps; val denoising loss {val_loss:.4}; model in {}",
        a.out.join("model").display()
    );
    Ok(())
}
