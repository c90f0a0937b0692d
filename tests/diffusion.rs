//! Stage II and generation on a tiny synthetic fixture, with a fixed linear motion codec
//! standing in for the VAE (an orthonormal projection of the K·D future onto d_z
//! directions and back), so these tests exercise the denoiser, the losses, the
//! scheduled history and the rollout without a trained VAE.

use glam::{Mat3, Vec3};
use hint::autograd::Var;
use hint::hint::canonical::{H, K};
use hint::hint::conditions::{TextCondition, TEXT_DIM};
use hint::hint::dataset::Clip;
use hint::hint::denoiser::{Denoiser, DenoiserConfig};
use hint::hint::diffusion::{Diffusion, Sampler};
use hint::hint::features::D;
use hint::hint::generate::{rest_histories, rest_pose, Generator, MotionCodec, SampleOptions};
use hint::hint::history_schedule::HistorySchedule;
use hint::hint::skeleton::{PersonMotion, Pose, Scene};
use hint::hint::train_diffusion::{
    predicted_histories, step_loss, train_loop, SceneRows, StepConfig,
};
use hint::nn::module::Ctx;
use hint::tensor::{SeededRng, Tensor, Transpose};
use std::sync::Arc;

const DZ: usize = 16;

/// `z = Pᵀ vec(f)`, `f̂ = P z` with P `[K·D, d_z]` orthonormal columns (stored `[d_z, K·D]`).
struct LinearCodec {
    p: Var,
    mean: Vec<f32>,
    std: Vec<f32>,
}

impl LinearCodec {
    fn new(mean: Vec<f32>, std: Vec<f32>, seed: u64) -> LinearCodec {
        let n = K * D;
        let mut rng = SeededRng::new(seed);
        let mut rows: Vec<Vec<f32>> = Vec::new();
        for _ in 0..DZ {
            let mut v = rng.normal_vec(n);
            for r in &rows {
                let d: f32 = v.iter().zip(r).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(r).for_each(|(a, b)| *a -= d * b);
            }
            let l = v.iter().map(|a| a * a).sum::<f32>().sqrt();
            v.iter_mut().for_each(|a| *a /= l);
            rows.push(v);
        }
        LinearCodec {
            p: Var::constant(Tensor::from_vec(rows.concat(), &[DZ, n])),
            mean,
            std,
        }
    }
}

impl MotionCodec for LinearCodec {
    fn latent_dim(&self) -> usize {
        DZ
    }
    fn latent_std(&self) -> f32 {
        2.0
    }
    fn encode(&self, _: &Ctx, _history: &Var, future: &Var) -> (Var, Var) {
        let b = future.shape()[0];
        let mu = future
            .reshape(&[b, K * D])
            .matmul_t(&self.p, Transpose::N, Transpose::T);
        let logvar = Var::constant(Tensor::full(&[b, DZ], -10.0));
        (mu, logvar)
    }
    fn decode(&self, _: &Ctx, z: &Var, _history: &Var) -> Var {
        let b = z.shape()[0];
        z.matmul_t(&self.p, Transpose::N, Transpose::N)
            .reshape(&[b, K, D])
    }
    fn stats(&self) -> (&[f32], &[f32]) {
        (&self.mean, &self.std)
    }
}

/// Two persons facing each other 1.4 m apart; style 0 sways sideways, style 1 steps
/// towards the partner and back; the phase offsets each clip.
fn scene(style: usize, phase: f32, frames: usize) -> Scene {
    let base = rest_pose();
    let persons = (0..2)
        .map(|i| {
            let yaw = if i == 0 { 0.0 } else { std::f32::consts::PI };
            let r = Mat3::from_rotation_y(yaw);
            let home = Vec3::new(0.0, 0.0, if i == 0 { -0.7 } else { 0.7 });
            let poses: Vec<Pose> = (0..frames)
                .map(|t| {
                    let s = phase + t as f32 * 0.12;
                    let shift = match style {
                        0 => Vec3::new(0.25 * s.sin(), 0.0, 0.0),
                        _ => Vec3::new(0.0, 0.0, 0.25 * s.sin()),
                    };
                    let mut pose = base;
                    // Arms swing with the motion so the rotations vary too.
                    for j in [18, 19, 20, 21] {
                        pose[j] += Vec3::new(0.0, 0.0, 0.1 * (s + j as f32).cos());
                    }
                    pose.map(|v| r * (v + shift) + home)
                })
                .collect();
            PersonMotion::from_positions(poses)
        })
        .collect();
    Scene {
        id: format!("s{style}-{phase}"),
        persons,
        fps: 30.0,
        captions: vec![format!("style {style}")],
    }
}

fn text(seed: u64) -> Arc<TextCondition> {
    let mut rng = SeededRng::new(seed);
    Arc::new(TextCondition {
        words: Tensor::from_vec(rng.normal_vec(3 * TEXT_DIM), &[3, TEXT_DIM]),
        sentence: rng.normal_vec(TEXT_DIM),
    })
}

struct Fixture {
    clips: Vec<(Clip, usize)>,
    codec: LinearCodec,
    texts: [Arc<TextCondition>; 2],
}

fn fixture() -> Fixture {
    let clips: Vec<(Clip, usize)> = (0..6)
        .map(|k| {
            (
                Clip::new(scene(k % 2, k as f32 * 0.9, H + 3 * K + 1)),
                k % 2,
            )
        })
        .collect();
    // Per-channel statistics of every person's windows.
    let mut rows: Vec<Vec<f32>> = Vec::new();
    for (c, _) in &clips {
        for s in c.window_starts() {
            for p in c.window(s).persons {
                rows.extend(p.features.chunks(D).map(|r| r.to_vec()));
            }
        }
    }
    let n = rows.len() as f32;
    let mean: Vec<f32> = (0..D)
        .map(|c| rows.iter().map(|r| r[c]).sum::<f32>() / n)
        .collect();
    let std: Vec<f32> = (0..D)
        .map(|c| {
            let v = rows.iter().map(|r| (r[c] - mean[c]).powi(2)).sum::<f32>() / n;
            if v.sqrt() < 1e-3 {
                1.0
            } else {
                v.sqrt()
            }
        })
        .collect();
    Fixture {
        clips,
        codec: LinearCodec::new(mean, std, 11),
        texts: [text(1), text(2)],
    }
}

fn run_of(f: &Fixture, clip: usize) -> Vec<SceneRows> {
    let (c, style) = &f.clips[clip];
    c.window_starts()
        .iter()
        .map(|&s| {
            SceneRows::from_window(
                &c.window(s),
                &f.codec,
                f.texts[*style].clone(),
                c.scene.frames(),
            )
        })
        .collect()
}

fn tiny() -> Denoiser {
    Denoiser::new(DenoiserConfig::preset("tiny", DZ).unwrap(), 3)
}

/// Mean squared error (normalised features) between the decoded DDIM sample and the
/// codec's reconstruction of the ground-truth future (so the codec's own projection
/// error, common to both, is left out), over every window of every clip.
fn sample_error(model: &Denoiser, f: &Fixture) -> f32 {
    let diffusion = Diffusion::cosine(10);
    let mut rng = SeededRng::new(5);
    let (mut err, mut n) = (0.0, 0usize);
    for c in 0..f.clips.len() {
        for rows in run_of(f, c) {
            let conds = hint::hint::conditions::WindowConditions::build(
                &rows.conditions(&f.codec),
                3,
                None,
            );
            let opts = SampleOptions {
                sampler: Sampler::Ddim,
                guidance: 1.0,
            };
            let z = hint::hint::generate::sample_latents(
                model, &diffusion, &conds, opts, 2.0, &mut rng,
            );
            let out = f
                .codec
                .decode(
                    &Ctx::eval(),
                    &Var::constant(z),
                    &Var::constant(conds.history.clone()),
                )
                .value();
            // The best the codec can do: its reconstruction of the ground truth.
            let gt_t = Tensor::from_vec(rows.futures.concat(), &[rows.futures.len(), K, D]);
            let (mu, _) = f.codec.encode(
                &Ctx::eval(),
                &Var::constant(conds.history.clone()),
                &Var::constant(gt_t),
            );
            let rec = f
                .codec
                .decode(&Ctx::eval(), &mu, &Var::constant(conds.history.clone()))
                .value();
            let gt: Vec<f32> = rec.data().to_vec();
            err += out
                .data()
                .iter()
                .zip(&gt)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f32>();
            n += gt.len();
        }
    }
    err / n as f32
}

#[test]
fn tiny_denoiser_learns_the_fixture() {
    let f = fixture();
    let model = tiny();
    let before = sample_error(&model, &f);
    let mut rng = SeededRng::new(7);
    let cfg = StepConfig::paper(10);
    let schedule = HistorySchedule {
        stage1: 10_000,
        stage2: 0,
        stage3: 0,
    };
    let losses = train_loop(
        &model,
        &f.codec,
        &cfg,
        &schedule,
        3e-3,
        240,
        &mut rng,
        |rng| (0..4).map(|_| run_of(&f, rng.below(6))).collect(),
        |_, _| {},
    );
    let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len() as f32;
    let d: Vec<f32> = losses.iter().map(|l| l.denoise).collect();
    let (first, last) = (mean(&d[..30]), mean(&d[d.len() - 30..]));
    println!("denoising loss {first:.4} -> {last:.4}");
    assert!(
        last < first / 10.0,
        "denoising loss {first} -> {last}: did not fall 10x"
    );
    let after = sample_error(&model, &f);
    println!("decoded sample error {before:.6} -> {after:.6}");
    assert!(
        after < before / 5.0,
        "decoded error {before} -> {after}: did not fall 5x"
    );
}

#[test]
fn scheduled_history_replaces_histories_with_predictions() {
    let f = fixture();
    let model = tiny();
    let diffusion = Diffusion::cosine(10);
    let current = vec![run_of(&f, 0)[0].clone(), run_of(&f, 1)[0].clone()];
    let gt_next = vec![run_of(&f, 0)[1].clone(), run_of(&f, 1)[1].clone()];
    let mut next = gt_next.clone();
    let mut rng = SeededRng::new(1);
    predicted_histories(
        &model,
        &f.codec,
        &diffusion,
        &current,
        &mut next,
        &[true, false],
        &mut rng,
    );
    assert_ne!(next[0].persons[0].history, gt_next[0].persons[0].history);
    assert!(next[0].persons[0].history.iter().all(|x| x.is_finite()));
    assert_eq!(next[1].persons[0].history, gt_next[1].persons[0].history);
    // The futures (targets) stay the ground truth.
    assert_eq!(next[0].futures, gt_next[0].futures);
    // A step with the predicted history still gives a finite loss.
    let (l, nums) = step_loss(
        &model,
        &f.codec,
        &diffusion,
        &next,
        &StepConfig::paper(10),
        &Ctx::eval(),
        &mut rng,
    );
    assert!(l.value().item().is_finite() && nums.rec.is_finite());
}

fn rollout(model: &Denoiser, codec: &LinearCodec, n: usize, seed: u64) -> Vec<Vec<Pose>> {
    let hist = rest_histories(n, 0.7);
    let mut g = Generator::new(
        model,
        codec,
        &hist,
        text(1),
        64,
        SampleOptions::default(),
        seed,
    )
    .unwrap();
    let mut out: Vec<Vec<Pose>> = g.initial_frames().to_vec();
    for w in 0..3 {
        if w == 2 {
            g.set_text(text(2), 32);
        }
        let win = g.next_window();
        assert_eq!(win.poses.len(), n);
        assert_eq!(win.seq_index, if w == 2 { 0 } else { w });
        assert_eq!(win.segment, usize::from(w == 2));
        for (o, p) in out.iter_mut().zip(win.poses) {
            assert_eq!(p.len(), K);
            o.extend(p);
        }
    }
    out
}

#[test]
fn rollouts_have_the_right_shape_and_are_deterministic() {
    let f = fixture();
    let model = tiny();
    for n in [2, 3] {
        let a = rollout(&model, &f.codec, n, 9);
        assert_eq!(a.len(), n);
        assert!(a.iter().all(|p| p.len() == H + 3 * K));
        assert!(a.iter().flatten().flatten().all(|v| v.is_finite()));
        let b = rollout(&model, &f.codec, n, 9);
        assert_eq!(a, b, "same seed, same bits");
        let c = rollout(&model, &f.codec, n, 10);
        assert_ne!(a, c, "another seed, another sample");
    }
    // Too many persons for the partner slots is an error, not a panic.
    let hist = rest_histories(5, 0.7);
    assert!(Generator::new(
        &model,
        &f.codec,
        &hist,
        text(1),
        64,
        SampleOptions::default(),
        0
    )
    .is_err());
}
