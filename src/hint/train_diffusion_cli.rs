//! `hint train diffusion`: Stage II on real data with the frozen motion VAE
//! (the step and the scheduled history are in [`crate::hint::train_diffusion`]).
//!
//! Runs of `--run-len` consecutive scene windows are drawn from the train split (mirror
//! augmentation with probability ½, random person order, a random caption of the clip).
//! AdamW (PyTorch defaults), learning rate linearly decayed to zero, global grad-norm
//! clipping at 1. The three phases of [`HistorySchedule::thirds`] (Table B-3's equal
//! stages) scale to `--steps`.
//!
//! Validation ([`crate::hint::train_diffusion_val`]) every `--val-every` steps, on two
//! fixed sets of `--val-windows` scene windows with ground-truth histories: the val
//! clips, and the same number of training windows ("train-fit", to tell under- from
//! over-fitting). Each reports the latent denoising loss and MPJPE in metres of the full
//! guided sampler's decoded future and of x̂₀ at a low and at the last step, beside the
//! VAE's own baselines (computed once). Everything goes to `OUT/log.jsonl`, one JSON
//! object per validation.
//!
//! At run boundaries every `--ckpt-every` steps the model (`model/`) and the training
//! state (`train.safetensors`: weights, AdamW moments, RNG, step) are written atomically
//! (temporary file, then rename; [`crate::hint::train_diffusion_ckpt`]); `--resume`
//! continues from it bit for bit, and refuses a checkpoint written with another preset,
//! condition set or `--steps`. A run never starts over an existing checkpoint without
//! `--resume`. No EMA: the short CPU runs this targets are shorter than the 0.999 EMA's
//! horizon. [`train`] is the library entry point of the command.

use crate::hint::conditions::{ConditionSwitches, TextCondition};
use crate::hint::dataset::{load_split, Clip, MotionSource, Split};
use crate::hint::denoiser::{Denoiser, DenoiserConfig};
use crate::hint::diffusion::Diffusion;
use crate::hint::generate::MotionCodec;
use crate::hint::history_schedule::HistorySchedule;
use crate::hint::text::cache::CaptionCache;
use crate::hint::text::TextEncoder;
use crate::hint::train_diffusion::{
    predicted_histories, step_loss, SceneRows, StepConfig, StepLosses,
};
use crate::hint::train_diffusion_ckpt::{self as ckpt, RunIdentity};
use crate::hint::train_diffusion_val::{Baselines, ValWindows, Validation};
use crate::hint::vae::MotionVae;
use crate::nn::module::{adamw_step, freeze, named_params, take_grads, Ctx};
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
    /// Scene windows per validation set (the val clips, and as many training windows).
    #[arg(long, default_value_t = 16)]
    pub val_windows: usize,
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

/// Seed of the validation passes' draws (the train-fit set uses the next one).
const VAL_SEED: u64 = 777;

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

/// Loads a CLS motion VAE (one person per window) for Stage II and generation, frozen
/// ([`freeze`]): Stage II differentiates through its decoder but never updates it.
pub fn load_vae(dir: &Path) -> Result<MotionVae, String> {
    let vae = MotionVae::load(dir)?;
    freeze(&vae);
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

/// What a `hint train diffusion` call did (for the caller and the tests).
#[derive(Clone, Debug)]
pub struct Stage2Report {
    /// Steps completed, counting those of a resumed checkpoint.
    pub steps: u64,
    /// The losses of every step this call ran, in order.
    pub losses: Vec<StepLosses>,
    /// The last validation on the validation clips (NaN before the first).
    pub val: Validation,
    /// The last validation on the fixed training windows (train-fit).
    pub fit: Validation,
    /// The VAE baselines on the validation windows.
    pub vae_val: Baselines,
    /// The VAE baselines on the train-fit windows.
    pub vae_fit: Baselines,
}

/// Runs `hint train diffusion` and prints its summary.
pub fn run(a: TrainDiffusionArgs) -> Result<(), String> {
    let r = train(&a)?;
    let model = a.out.join("model");
    let saved = if model.is_dir() {
        format!("model in {}", model.display())
    } else {
        "no model saved".to_string()
    };
    println!(
        "trained {} steps; val denoising loss {:.4}; MPJPE val / train-fit: sampled {:.4} / {:.4} m, \
         x̂₀ at a low step {:.4} / {:.4} m, at the last step {:.4} / {:.4} m (VAE floor {:.4} / \
         {:.4} m, Dec(0) {:.4} / {:.4} m); {saved}",
        r.steps,
        r.val.denoise,
        r.val.sampled_mpjpe,
        r.fit.sampled_mpjpe,
        r.val.x0_mpjpe,
        r.fit.x0_mpjpe,
        r.val.x0_last_mpjpe,
        r.fit.x0_last_mpjpe,
        r.vae_val.floor,
        r.vae_fit.floor,
        r.vae_val.zero,
        r.vae_fit.zero,
    );
    Ok(())
}

/// Checks the numeric arguments.
fn check_args(a: &TrainDiffusionArgs) -> Result<(), String> {
    if a.batch == 0 || a.run_len == 0 || a.steps == 0 {
        return Err("--batch, --run-len and --steps must be positive".into());
    }
    if a.val_every == 0 || a.ckpt_every == 0 || a.val_windows == 0 {
        return Err("--val-every, --ckpt-every and --val-windows must be positive".into());
    }
    if !(a.lr.is_finite() && a.lr > 0.0) {
        return Err(format!("--lr {}: must be a positive number", a.lr));
    }
    // Checkpoints sit at run boundaries (a run's later windows depend on the
    // predicted histories of its earlier ones), so a stop elsewhere could not resume.
    if a.stop_at.is_some_and(|s| s % a.run_len as u64 != 0) {
        return Err(format!(
            "--stop-at must be a multiple of --run-len {} (checkpoints sit at run boundaries)",
            a.run_len
        ));
    }
    Ok(())
}

/// Trains (or continues) Stage II as `hint train diffusion` does: the library entry
/// point of the command (module docs).
pub fn train(a: &TrainDiffusionArgs) -> Result<Stage2Report, String> {
    check_args(a)?;
    let mut config = DenoiserConfig::preset(&a.preset, 0)?;
    config.switches = ConditionSwitches::without(&a.without)?;
    let vae = load_vae(&a.vae).map_err(|e| format!("--vae {}: {e}", a.vae.display()))?;
    config.latent_dim = vae.config.latent_dim;
    let vae_dir =
        std::fs::canonicalize(&a.vae).map_err(|e| format!("--vae {}: {e}", a.vae.display()))?;
    let ckpt_file = a.out.join(ckpt::TRAIN_FILE);
    if a.resume && !ckpt_file.is_file() {
        return Err(format!(
            "--resume: no checkpoint {} to continue (drop --resume to start a new run)",
            ckpt_file.display()
        ));
    }
    if !a.resume && ckpt_file.exists() {
        return Err(format!(
            "{} holds an earlier run's checkpoint: pass --resume to continue it, or choose \
             another --out",
            ckpt_file.display()
        ));
    }
    let model = Denoiser::new(config, a.seed);
    let params = named_params(&model, "");
    let run_id = RunIdentity {
        preset: &a.preset,
        config,
        total_steps: a.steps,
        vae_dir: &vae_dir,
    };
    let (mut opt, mut rng, mut step) = if a.resume {
        ckpt::resume(&ckpt_file, &params, &run_id)?
    } else {
        (
            AdamW::new(AdamWConfig::default()),
            SeededRng::new(a.seed ^ 0xd1ff_5eed),
            0,
        )
    };
    let train = load_clips(&a.data, Split::Train)?;
    let val = load_clips(&a.data, Split::Val)?;
    if train.is_empty() {
        return Err("no training clips in the --data folders".into());
    }
    let mut texts = TextTable::open(a.text_encoder.as_deref())?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| format!("{}: cannot create: {e}", a.out.display()))?;
    let mut log = ckpt::open_log(&a.out.join("log.jsonl"), a.resume.then_some(step))?;
    let mp = config.max_partners;
    let val_src = if val.is_empty() { &train } else { &val };
    let val_set = ValWindows::from_clips(val_src, a.val_windows, &vae, mp, |c| texts.get(c))?;
    let fit_set = ValWindows::from_clips(&train, a.val_windows, &vae, mp, |c| texts.get(c))?;
    let (vae_val, vae_fit) = (val_set.baselines(&vae), fit_set.baselines(&vae));
    let mut cfg = StepConfig::paper(config.diffusion_steps);
    cfg.weights.penetration = a.penetration;
    let diffusion = Diffusion::cosine(config.diffusion_steps);
    let low_t = config.diffusion_steps / 5;
    let validate = |model: &Denoiser| {
        (
            val_set.validate(model, &vae, &diffusion, &cfg, low_t, VAL_SEED),
            fit_set.validate(model, &vae, &diffusion, &cfg, low_t, VAL_SEED + 1),
        )
    };
    let schedule = HistorySchedule::thirds(a.steps);
    let lr = LrSchedule::LinearToZero {
        lr: a.lr,
        total_steps: a.steps,
    };
    let stop = a.stop_at.unwrap_or(a.steps).min(a.steps);
    println!(
        "denoiser {} ({} parameters), {} train / {} val clips, VAE {}",
        a.preset,
        model.num_params(),
        train.len(),
        val.len(),
        vae_dir.display()
    );
    println!(
        "validation: {} val rows, {} train-fit rows, x̂₀ at t = {low_t} and {}; VAE MPJPE \
         val / train-fit: floor Dec(μ) {:.4} / {:.4} m, Dec(0) {:.4} / {:.4} m",
        val_set.rows(),
        fit_set.rows(),
        config.diffusion_steps - 1,
        vae_val.floor,
        vae_fit.floor,
        vae_val.zero,
        vae_fit.zero
    );
    let bar = crate::hint::progress::bar(a.steps, step, "steps");
    let (mut v, mut f) = if step >= stop {
        // Nothing left to train: report the checkpoint as it is.
        validate(&model)
    } else {
        (Validation::nan(), Validation::nan())
    };
    let mut losses = Vec::new();
    let mut last_ckpt = step;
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
            losses.push(nums);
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
                (v, f) = validate(&model);
                let line = serde_json::json!({"step": step, "loss": nums.total,
                    "denoise": nums.denoise, "rec": nums.rec, "interaction": nums.interaction,
                    "grad_norm": gnorm, "lr": lr.lr(step - 1),
                    "p_pred": schedule.predicted_probability(step),
                    "val_denoise": v.denoise, "val_rec": v.rec, "val_mpjpe": v.sampled_mpjpe,
                    "val_x0_mpjpe": v.x0_mpjpe, "val_x0_last_mpjpe": v.x0_last_mpjpe,
                    "fit_denoise": f.denoise, "fit_mpjpe": f.sampled_mpjpe,
                    "fit_x0_mpjpe": f.x0_mpjpe, "fit_x0_last_mpjpe": f.x0_last_mpjpe,
                    "vae_val_mpjpe": vae_val.floor, "vae_fit_mpjpe": vae_fit.floor,
                    "vae_zero_val_mpjpe": vae_val.zero, "vae_zero_fit_mpjpe": vae_fit.zero,
                    "x0_t": low_t});
                writeln!(log, "{line}").map_err(|e| format!("log.jsonl: {e}"))?;
            }
            bar.set_message(format!(
                "loss {:.4} (x0 {:.4} rec {:.4} ia {:.2e}) |g| {gnorm:.2} p_pred {:.2} | val x0 \
                 {:.4} | MPJPE val/fit m: sampled {:.3}/{:.3} guess {:.3}/{:.3} floor {:.3}",
                nums.total,
                nums.denoise,
                nums.rec,
                nums.interaction,
                schedule.predicted_probability(step),
                v.denoise,
                v.sampled_mpjpe,
                f.sampled_mpjpe,
                v.x0_last_mpjpe,
                f.x0_last_mpjpe,
                vae_val.floor,
            ));
            bar.set_position(step);
            if step >= stop {
                break;
            }
        }
        if step - last_ckpt >= a.ckpt_every || step >= stop {
            ckpt::save(&a.out, &model, &run_id, step, &rng, &opt)?;
            last_ckpt = step;
        }
    }
    crate::hint::progress::finish(bar);
    Ok(Stage2Report {
        steps: step,
        losses,
        val: v,
        fit: f,
        vae_val,
        vae_fit,
    })
}
