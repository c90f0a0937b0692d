//! Seconds per generated 16-frame window (all persons), 10 diffusion steps with
//! classifier-free guidance (conditional and text-free rows batched in one pass), plus
//! the VAE decode and the re-canonicalisation, for 2 and 3 persons and both presets
//! (denoiser and VAE of the same preset, freshly initialised: the speed does not depend
//! on the weights' values). PERF-BASELINES.md has PyTorch's figure for the paper size
//! (0.35 s / 0.40 s for 2 / 3 persons on 2 threads).
//!
//! Run: `cargo bench --bench generate` (threads: `HINT_THREADS`, default 2). Prints the
//! median and the minimum of the repetitions.

use hint::hint::conditions::{TextCondition, TEXT_DIM};
use hint::hint::denoiser::{Denoiser, DenoiserConfig};
use hint::hint::features::D;
use hint::hint::generate::{rest_histories, Generator, SampleOptions};
use hint::hint::vae::{LatentSpace, MotionVae, VaeConfig};
use hint::nn::checkpoint::NormStats;
use hint::tensor::{SeededRng, Tensor};
use std::sync::Arc;
use std::time::Instant;

mod common;

fn main() {
    let (threads, pool) = common::pool("HINT_THREADS");
    pool.install(|| {
        println!("generation, 16-frame window, 10 steps, CFG w=5, {threads} threads; median / min");
        let mut rng = SeededRng::new(1);
        let text = Arc::new(TextCondition {
            words: Tensor::from_vec(rng.normal_vec(16 * TEXT_DIM), &[16, TEXT_DIM]),
            sentence: rng.normal_vec(TEXT_DIM),
        });
        for (preset, reps) in [("small", 7), ("paper", 3)] {
            let vcfg = VaeConfig::preset(preset, LatentSpace::Canonical).expect("preset");
            let norm = NormStats {
                mean: vec![0.0; D],
                std: vec![1.0; D],
            };
            let vae = MotionVae::new(vcfg, preset, norm, 1);
            let dcfg = DenoiserConfig::preset(preset, vcfg.latent_dim).expect("preset");
            let den = Denoiser::new(dcfg, 2);
            for n in [2, 3] {
                let hist = rest_histories(n, 0.6);
                let mut g = Generator::new(&den, &vae, &hist, text.clone(), 300, SampleOptions::default(), 3)
                    .expect("generator");
                g.next_window();
                let v: Vec<f64> = (0..reps)
                    .map(|_| {
                        let t0 = Instant::now();
                        g.next_window();
                        t0.elapsed().as_secs_f64()
                    })
                    .collect();
                println!(
                    "{preset:>5} ({:.1} M denoiser params) {n} persons: {:.3} s / {:.3} s per window",
                    den.num_params() as f64 / 1e6,
                    common::median(v.clone()),
                    common::min(&v),
                );
            }
        }
    });
}
