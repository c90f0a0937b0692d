//! Motion VAE speed for the `small` and `paper` presets (CLS, W = 262): training steps/s
//! at batch 64 (encode with reparameterisation, decode, Eq. 9 + consistency loss,
//! backward, grad clipping, AdamW) and encode / decode latency at batch 1 (one window
//! of autoregressive generation) and 64, eval mode. Inputs are random normalised
//! features; the speed does not depend on their values.
//!
//! Run: `cargo bench --bench vae` (threads: `HINT_THREADS`, default 2). Prints the
//! median and the minimum of the repetitions (the minimum is the least disturbed by
//! other processes on a shared machine).

use hint::autograd::{no_grad, Var};
use hint::hint::features::D;
use hint::hint::vae::{LatentSpace, MotionVae, VaeConfig};
use hint::hint::vae_loss::{vae_loss, LossWeights};
use hint::nn::checkpoint::NormStats;
use hint::nn::module::{adamw_step, named_params, take_grads, Ctx};
use hint::nn::optim::{clip_grad_norm_named, AdamW, AdamWConfig};
use hint::tensor::Tensor;

mod common;

/// `(median, minimum)` wall ms of `f` over `reps` runs after `warm` warm-up runs.
fn time_ms(warm: usize, reps: usize, f: impl FnMut()) -> (f64, f64) {
    let v = common::samples_ms(warm, reps, f);
    let fastest = common::min(&v);
    (common::median(v), fastest)
}

fn main() {
    let (threads, pool) = common::pool("HINT_THREADS");
    pool.install(|| {
        println!("motion VAE (CLS, H=4, K=16, W=262), {threads} threads; median / min");
        for (preset, reps) in [("small", 10), ("paper", 3)] {
            let cfg = VaeConfig::preset(preset, LatentSpace::Canonical).expect("preset");
            let norm = NormStats {
                mean: vec![0.0; D],
                std: vec![1.0; D],
            };
            let m = MotionVae::new(cfg, preset, norm, 1);
            let params = named_params(&m, "");
            let mut opt = AdamW::new(AdamWConfig::default());
            let b = 64;
            let h = Var::constant(Tensor::randn(&[b, 4, D], 2));
            let f = Var::constant(Tensor::randn(&[b, 16, D], 3));
            let mut seed = 0u64;
            let (med, min) = time_ms(1, reps, || {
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
            println!(
                "{preset:>5} ({:.2} M params): train step B=64 {med:8.1} / {min:8.1} ms = {:.2} / {:.2} steps/s",
                m.num_params() as f64 / 1e6,
                1e3 / med,
                1e3 / min
            );
            for bb in [1usize, 64] {
                let h = Var::constant(Tensor::randn(&[bb, 4, D], 4));
                let f = Var::constant(Tensor::randn(&[bb, 16, D], 5));
                let z = Var::constant(Tensor::randn(&[bb, cfg.latent_dim], 6));
                let ctx = Ctx::eval();
                let (em, en) = time_ms(2, reps * 3, || {
                    no_grad(|| m.encode(&ctx, &h, &f));
                });
                let (dm, dn) = time_ms(2, reps * 3, || {
                    no_grad(|| m.decode(&ctx, &z, &h));
                });
                println!(
                    "{preset:>5}: B={bb:<2} encode {em:7.2} / {en:7.2} ms, decode {dm:7.2} / {dn:7.2} ms"
                );
            }
        }
    });
}
