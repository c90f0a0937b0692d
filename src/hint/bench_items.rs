//! The measured items of `hint bench` (driver in [`crate::hint::bench`]): each runs in
//! its own child process, so the process's peak resident set (VmHWM) is that item's.
//!
//! Every item returns [`Metric`]s with two readings: the median wall time (or rate) of
//! its repetitions, and the CPU time all threads spent per repetition divided by the
//! thread count. On a machine shared with other work the wall reading includes time
//! the threads waited for a core; the CPU reading does not (it does include rayon
//! workers spinning briefly while they wait for work), so it estimates what an idle
//! machine would show.

use crate::autograd::{no_grad, Var};
use crate::hint::canonical::{Rigid, H, K};
use crate::hint::conditions::{TextCondition, TEXT_DIM};
use crate::hint::denoiser::{Denoiser, DenoiserConfig};
use crate::hint::diffusion::Diffusion;
use crate::hint::features::D;
use crate::hint::generate::{rest_histories, Generator, SampleOptions};
use crate::hint::train_diffusion::{step_loss, RunPerson, SceneRows, StepConfig};
use crate::hint::vae::{LatentSpace, MotionVae, VaeConfig};
use crate::hint::vae_loss::{vae_loss, LossWeights};
use crate::nn::checkpoint::NormStats;
use crate::nn::module::{adamw_step, freeze, named_params, take_grads, Ctx};
use crate::nn::optim::{clip_grad_norm_named, AdamW, AdamWConfig};
use crate::nn::transformer::{Activation, EncoderLayerConfig, TransformerEncoderLayer};
use crate::tensor::gemm::{gemm, Transpose};
use crate::tensor::{SeededRng, Tensor};
use serde::{Deserialize, Serialize};
use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;

/// One figure of an item.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Metric {
    /// Stable name shared with the PyTorch script (`gemm.NT.64x512x512`, `encoder.d512`, ...).
    pub key: String,
    /// `ms`, `s` (lower is better) or `GFLOP/s` (higher is better).
    pub unit: String,
    /// Median by the wall clock.
    pub wall: f64,
    /// From CPU time per repetition divided by the thread count (an idle machine's wall).
    pub cpu: Option<f64>,
}

/// Item names in the order `hint bench` runs them.
pub const ITEMS: [&str; 9] = [
    "gemm",
    "encoder_d512",
    "encoder_d128",
    "vae_train_small",
    "vae_train_paper",
    "denoiser_train_small",
    "denoiser_train_paper",
    "generate_small",
    "generate_paper",
];

/// The eight GEMM shapes of PERF-BASELINES: `(B layout, M, K, N)`, A always `[M, K]`.
pub const GEMM_SHAPES: [(Transpose, usize, usize, usize); 8] = [
    (Transpose::N, 32, 128, 128),
    (Transpose::N, 64, 512, 512),
    (Transpose::N, 256, 512, 1024),
    (Transpose::N, 1024, 1024, 1024),
    (Transpose::T, 32, 128, 128),
    (Transpose::T, 64, 512, 512),
    (Transpose::T, 256, 512, 1024),
    (Transpose::T, 1024, 1024, 1024),
];

/// Nanoseconds of CPU time all threads of this process have used
/// (`CLOCK_PROCESS_CPUTIME_ID`, exact at the moment of the call, unlike the per-task
/// `schedstat` counters that can lag a running thread by a scheduler tick); `None`
/// where the clock is not available.
pub fn cpu_ns() -> Option<u64> {
    #[cfg(target_os = "linux")]
    {
        #[repr(C)]
        struct Timespec {
            secs: i64,
            nanos: i64,
        }
        extern "C" {
            fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
        }
        /// Linux's `CLOCK_PROCESS_CPUTIME_ID`.
        const PROCESS_CPUTIME: i32 = 2;
        let mut ts = Timespec { secs: 0, nanos: 0 };
        // SAFETY: clock_gettime writes one timespec to the pointer it is given.
        let rc = unsafe { clock_gettime(PROCESS_CPUTIME, &mut ts) };
        if rc == 0 {
            return Some(ts.secs as u64 * 1_000_000_000 + ts.nanos as u64);
        }
    }
    None
}

/// This process's peak resident set in MiB (`VmHWM` of `/proc/self/status`).
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// `(median wall seconds, CPU seconds per repetition / threads)` of `f` over `reps`
/// repetitions after `warm` untimed ones.
pub fn measure(warm: usize, reps: usize, mut f: impl FnMut()) -> (f64, Option<f64>) {
    for _ in 0..warm {
        f();
    }
    let threads = rayon::current_num_threads() as f64;
    let c0 = cpu_ns();
    let mut wall: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    let cpu = cpu_ns()
        .zip(c0)
        .map(|(b, a)| (b - a) as f64 * 1e-9 / reps as f64 / threads);
    wall.sort_by(|a, b| a.total_cmp(b));
    (wall[wall.len() / 2], cpu)
}

fn timed(key: &str, unit: &str, (wall, cpu): (f64, Option<f64>)) -> Metric {
    let scale = if unit == "ms" { 1e3 } else { 1.0 };
    Metric {
        key: key.to_string(),
        unit: unit.to_string(),
        wall: wall * scale,
        cpu: cpu.map(|c| c * scale),
    }
}

/// Runs item `name` (one of [`ITEMS`]); `quick` cuts the repetitions for a smoke run.
pub fn run_item(name: &str, quick: bool) -> Result<Vec<Metric>, String> {
    let r = |full: usize| if quick { 1.max(full / 3) } else { full };
    Ok(match name {
        "gemm" => gemm_item(quick),
        "encoder_d512" => vec![encoder(512, 1024, r(15))],
        "encoder_d128" => vec![encoder(128, 256, r(40))],
        "vae_train_small" => vec![vae_train("small", r(10))],
        "vae_train_paper" => vec![vae_train("paper", r(4))],
        "denoiser_train_small" => vec![denoiser_train("small", r(6))],
        "denoiser_train_paper" => vec![denoiser_train("paper", r(3))],
        "generate_small" => vec![generate("small", r(9))],
        "generate_paper" => vec![generate("paper", r(5))],
        _ => {
            return Err(format!(
                "bench item {name:?}: expected one of {}",
                ITEMS.join(", ")
            ))
        }
    })
}

/// GFLOP/s of [`gemm`] on [`GEMM_SHAPES`]; each repetition is a batch of calls of
/// about 4 ms so the clock's resolution does not matter.
fn gemm_item(quick: bool) -> Vec<Metric> {
    let mut out = Vec::new();
    for (tb, m, k, n) in GEMM_SHAPES {
        let mut rng = SeededRng::new(1);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(k * n);
        let mut c = vec![0.0f32; m * n];
        let mut call = || {
            gemm(m, k, n, &a, Transpose::N, black_box(&b), tb, &mut c, false);
            black_box(&c);
        };
        let t = Instant::now();
        call();
        let batch = ((4e-3 / t.elapsed().as_secs_f64().max(1e-7)) as usize).clamp(1, 10_000);
        let (wall, cpu) = measure(1, if quick { 5 } else { 15 }, || {
            for _ in 0..batch {
                call();
            }
        });
        let gflop = 2.0 * (m * k * n) as f64 / 1e9 * batch as f64;
        out.push(Metric {
            key: format!("gemm.N{tb:?}.{m}x{k}x{n}"),
            unit: "GFLOP/s".into(),
            wall: gflop / wall,
            cpu: cpu.map(|c| gflop / c),
        });
    }
    out
}

/// One post-norm encoder layer (4 heads, GELU, dropout 0.1) forward + backward at
/// B = 64, T = 24, loss mean(y²), as PERF-BASELINES timed `nn.TransformerEncoderLayer`.
fn encoder(d: usize, ff: usize, reps: usize) -> Metric {
    let cfg = EncoderLayerConfig {
        d_model: d,
        heads: 4,
        ff,
        dropout: 0.1,
        activation: Activation::Gelu,
        norm_first: false,
        eps: 1e-5,
    };
    let layer = TransformerEncoderLayer::new(cfg, &mut SeededRng::new(1));
    let x = Var::constant(Tensor::randn(&[64, 24, d], 2));
    let mut seed = 0;
    let t = measure(3, reps, || {
        seed += 1;
        let y = layer.forward(&Ctx::train(seed), &x, None);
        black_box(y.square().mean().backward());
    });
    timed(&format!("encoder.d{d}"), "ms", t)
}

fn unit_stats() -> NormStats {
    NormStats {
        mean: vec![0.0; D],
        std: vec![1.0; D],
    }
}

/// One VAE training step at batch 64 (encode with reparameterisation, decode, Eq. 9 +
/// consistency loss, backward, clipping, AdamW), as in `benches/vae.rs`.
fn vae_train(preset: &str, reps: usize) -> Metric {
    let cfg = VaeConfig::preset(preset, LatentSpace::Canonical).expect("preset");
    let m = MotionVae::new(cfg, preset, unit_stats(), 1);
    let params = named_params(&m, "");
    let mut opt = AdamW::new(AdamWConfig::default());
    let h = Var::constant(Tensor::randn(&[64, H, D], 2));
    let f = Var::constant(Tensor::randn(&[64, K, D], 3));
    let mut seed = 0u64;
    let t = measure(1, reps, || {
        seed += 1;
        let ctx = Ctx::train(seed);
        let (z, mu, lv) = m.encode_sample(&ctx, &h, &f, seed);
        let pred = m.decode(&ctx, &z, &h);
        let loss = vae_loss(&pred, &f, &h, &mu, &lv, &m.stats, LossWeights::default());
        let mut grads = loss.total.backward();
        let mut g = take_grads(&params, &mut grads);
        clip_grad_norm_named(&mut g, 1.0);
        adamw_step(&mut opt, 1e-4, &params, &g);
    });
    timed(&format!("vae_train.{preset}"), "ms", t)
}

/// A random text condition of 16 word tokens.
fn text_condition(rng: &mut SeededRng) -> Arc<TextCondition> {
    Arc::new(TextCondition {
        words: Tensor::from_vec(rng.normal_vec(16 * TEXT_DIM), &[16, TEXT_DIM]),
        sentence: rng.normal_vec(TEXT_DIM),
    })
}

/// One Stage II step at batch 64 two-person scenes (128 denoiser rows): the trainer's
/// own `step_loss` (VAE encode of the targets, denoiser forward, decoder in the loop,
/// Eq. 10 losses), backward, clipping, AdamW. Inputs are random; speed does not depend
/// on their values.
fn denoiser_train(preset: &str, reps: usize) -> Metric {
    let vcfg = VaeConfig::preset(preset, LatentSpace::Canonical).expect("preset");
    let vae = MotionVae::new(vcfg, preset, unit_stats(), 1);
    freeze(&vae); // as `train diffusion` loads it
    let dcfg = DenoiserConfig::preset(preset, vcfg.latent_dim).expect("preset");
    let model = Denoiser::new(dcfg, 2);
    let diffusion = Diffusion::cosine(dcfg.diffusion_steps);
    let params = named_params(&model, "");
    let mut opt = AdamW::new(AdamWConfig::default());
    let mut rng = SeededRng::new(3);
    let second = Rigid {
        r: glam::Mat3::from_rotation_y(2.5),
        t: glam::Vec3::new(0.8, 0.0, -0.4),
    };
    let scenes: Vec<SceneRows> = (0..64)
        .map(|i| SceneRows {
            persons: [Rigid::IDENTITY, second]
                .iter()
                .map(|&transform| RunPerson {
                    history: rng.normal_vec(H * D),
                    transform,
                })
                .collect(),
            futures: (0..2).map(|_| rng.normal_vec(K * D)).collect(),
            future_frames: vec![Rigid::IDENTITY, second],
            // A caption per scene, as PyTorch's counterpart has: hint projects the text
            // memory once per distinct caption, so one caption for the whole batch would
            // flatter it. Both persons of a scene share theirs, as in training.
            text: text_condition(&mut rng),
            seq_index: i % 8,
            total_frames: 300,
        })
        .collect();
    let step_cfg = StepConfig::paper(dcfg.diffusion_steps);
    let t = measure(1, reps, || {
        let ctx = Ctx::train(rng.next_u64_raw());
        let (loss, _) = step_loss(&model, &vae, &diffusion, &scenes, &step_cfg, &ctx, &mut rng);
        let mut grads = loss.backward();
        let mut g = take_grads(&params, &mut grads);
        clip_grad_norm_named(&mut g, 1.0);
        adamw_step(&mut opt, 1e-4, &params, &g);
    });
    timed(&format!("denoiser_train.{preset}"), "ms", t)
}

/// Seconds per generated 16-frame window, 2 persons, 10 steps, CFG (both branches in
/// one batch), decode and re-canonicalisation included.
fn generate(preset: &str, reps: usize) -> Metric {
    let vcfg = VaeConfig::preset(preset, LatentSpace::Canonical).expect("preset");
    let vae = MotionVae::new(vcfg, preset, unit_stats(), 1);
    let dcfg = DenoiserConfig::preset(preset, vcfg.latent_dim).expect("preset");
    let den = Denoiser::new(dcfg, 2);
    let text = text_condition(&mut SeededRng::new(1));
    let hist = rest_histories(2, 0.6);
    let mut g = Generator::new(&den, &vae, &hist, text, 300, SampleOptions::default(), 3)
        .expect("generator");
    let t = no_grad(|| {
        measure(1, reps, || {
            black_box(g.next_window());
        })
    });
    timed(&format!("generate.{preset}"), "s", t)
}
