//! Stage II with a frozen VAE ([`hint::nn::module::freeze`]): the denoiser's gradient is
//! the same, bit for bit, as with a VAE whose weights are parameters, no VAE weight gets a
//! gradient, and the decoded terms of Eq. 10 still reach the denoiser through the frozen
//! decoder.

use glam::{Mat3, Vec3};
use hint::hint::canonical::{Rigid, H, K};
use hint::hint::conditions::{TextCondition, TEXT_DIM};
use hint::hint::denoiser::{Denoiser, DenoiserConfig};
use hint::hint::diffusion::Diffusion;
use hint::hint::features::D;
use hint::hint::train_diffusion::{step_loss, RunPerson, SceneRows, StepConfig};
use hint::hint::vae::{LatentSpace, MotionVae, VaeConfig};
use hint::nn::checkpoint::NormStats;
use hint::nn::module::{freeze, named_params, take_grads, Ctx};
use hint::nn::params::NamedTensors;
use hint::tensor::{SeededRng, Tensor};
use std::sync::Arc;

fn vae(seed: u64) -> MotionVae {
    let cfg = VaeConfig::preset("tiny", LatentSpace::Canonical).unwrap();
    let stats = NormStats {
        mean: vec![0.0; D],
        std: vec![1.0; D],
    };
    MotionVae::new(cfg, "tiny", stats, seed)
}

/// Four random two-person scenes (eight denoiser rows).
fn scenes(rng: &mut SeededRng) -> Vec<SceneRows> {
    let text = Arc::new(TextCondition {
        words: Tensor::from_vec(rng.normal_vec(4 * TEXT_DIM), &[4, TEXT_DIM]),
        sentence: rng.normal_vec(TEXT_DIM),
    });
    let second = Rigid {
        r: Mat3::from_rotation_y(2.0),
        t: Vec3::new(0.6, 0.0, -0.3),
    };
    (0..4)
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
            text: text.clone(),
            seq_index: i,
            total_frames: 64,
        })
        .collect()
}

/// One Stage II step's loss bits, the denoiser's gradients, and how many VAE weights got
/// a gradient.
fn step(
    model: &Denoiser,
    codec: &MotionVae,
    cfg: &StepConfig,
    seed: u64,
) -> (u32, NamedTensors, usize) {
    let diffusion = Diffusion::cosine(model.config.diffusion_steps);
    let mut rng = SeededRng::new(seed);
    let sc = scenes(&mut rng);
    let (loss, _) = step_loss(
        model,
        codec,
        &diffusion,
        &sc,
        cfg,
        &Ctx::train(seed),
        &mut rng,
    );
    let mut grads = loss.backward();
    let den = take_grads(&named_params(model, ""), &mut grads);
    let vae_grads = take_grads(&named_params(codec, ""), &mut grads).len();
    (loss.value().item().to_bits(), den, vae_grads)
}

#[test]
fn a_frozen_vae_gives_the_same_denoiser_gradient_and_none_of_its_own() {
    let dcfg = DenoiserConfig::preset("tiny", 16).unwrap();
    let model = Denoiser::new(dcfg, 4);
    // Move every weight off its (partly zero) initialisation, so that every gradient
    // below is non-zero and the bit-for-bit comparison covers the whole denoiser.
    let mut rng = SeededRng::new(5);
    for (_, p) in named_params(&model, "") {
        let noise = rng.normal_vec(p.numel());
        p.update(|t| {
            t.data_mut()
                .iter_mut()
                .zip(noise)
                .for_each(|(w, e)| *w += 0.02 * e)
        });
    }
    let mut cfg = StepConfig::paper(dcfg.diffusion_steps);
    // Every row inside the interaction regularisers' cut-off, so those terms carry weight.
    cfg.cutoff = dcfg.diffusion_steps;
    let live = vae(9);
    let frozen = vae(9);
    freeze(&frozen);
    assert!(named_params(&frozen, "")
        .iter()
        .all(|(_, p)| !p.requires_grad()));

    let (loss_a, grad_a, vae_a) = step(&model, &live, &cfg, 21);
    let (loss_b, grad_b, vae_b) = step(&model, &frozen, &cfg, 21);
    assert!(vae_a > 0, "a live VAE's decoder weights get gradients");
    assert_eq!(vae_b, 0, "a frozen VAE's weights get no gradient");
    assert_eq!(loss_a, loss_b);
    assert_eq!(grad_a.len(), named_params(&model, "").len());
    assert_eq!(
        grad_a.names().collect::<Vec<_>>(),
        grad_b.names().collect::<Vec<_>>()
    );
    for (n, g) in grad_a.iter() {
        let a: Vec<u32> = g.data().iter().map(|x| x.to_bits()).collect();
        let b: Vec<u32> = grad_b
            .get(n)
            .unwrap()
            .data()
            .iter()
            .map(|x| x.to_bits())
            .collect();
        assert_eq!(a, b, "denoiser gradient `{n}` changed with a frozen VAE");
    }

    // The decoded reconstruction term reaches the denoiser through the frozen decoder:
    // dropping it changes the denoiser's gradient.
    let mut no_rec = cfg;
    no_rec.rec_weight = 0.0;
    let (_, grad_c, _) = step(&model, &frozen, &no_rec, 21);
    let live: Vec<&str> = grad_a.names().collect();
    for n in live {
        assert!(grad_a.get(n).unwrap().data().iter().any(|&x| x != 0.0));
        assert_ne!(
            grad_a.get(n).unwrap().data(),
            grad_c.get(n).unwrap().data(),
            "denoiser gradient `{n}` does not depend on the decoded reconstruction term"
        );
    }
}
