//! Motion VAE (Stage I): learning, rigid invariance of the canonical encoding,
//! save/load, bit-for-bit resume. Fixtures are synthetic two-person scenes built here.

mod data_support;

use data_support::{synthetic_motion, temp_dir, yaw_translate};
use glam::Vec3;
use hint::autograd::{no_grad, Var};
use hint::hint::dataset::Clip;
use hint::hint::skeleton::{PersonMotion, Scene};
use hint::hint::train_vae::{train, DataSplits, TrainOptions};
use hint::hint::vae::{
    stack_windows, vae_windows, window_stats, LatentSpace, MotionVae, VaeConfig, VaeWindow,
};
use hint::hint::vae_loss::LossWeights;
use hint::nn::module::Ctx;
use hint::tensor::Tensor;
use std::path::Path;

fn scene(frames: usize, yaw: f32, t: Vec3) -> Clip {
    let a = yaw_translate(&synthetic_motion(frames, 0.0), yaw, t);
    let b = yaw_translate(&synthetic_motion(frames, 1.3), yaw, t);
    Clip::new(Scene {
        id: "synthetic".into(),
        persons: vec![
            PersonMotion::from_positions(a),
            PersonMotion::from_positions(b),
        ],
        fps: 30.0,
        captions: vec!["two people".into()],
    })
}

fn options(out: &Path, latent: LatentSpace, steps: u64) -> TrainOptions {
    TrainOptions {
        preset: "tiny".into(),
        config: VaeConfig::preset("tiny", latent).unwrap(),
        steps,
        batch: 8,
        lr: 2e-3,
        ema_decay: 0.9,
        run_len: 2,
        val_every: 100,
        ckpt_every: 20,
        seed: 7,
        out: out.to_path_buf(),
        resume: false,
        progress: false,
        weights: LossWeights::default(),
        stop_at: None,
    }
}

fn data() -> Vec<DataSplits> {
    vec![DataSplits {
        name: "synthetic".into(),
        train: vec![scene(220, 0.0, Vec3::ZERO)],
        val: vec![scene(90, 0.5, Vec3::new(1.0, 0.0, 2.0))],
        test: Vec::new(),
    }]
}

#[test]
fn tiny_vae_reconstruction_loss_falls_five_fold() {
    let out = temp_dir("vae-learn");
    let r = train(&options(&out, LatentSpace::Canonical, 1000), &data()).unwrap();
    println!("{r:?}");
    assert!(
        r.first_rec >= 5.0 * r.last_rec,
        "reconstruction loss fell only from {} to {}",
        r.first_rec,
        r.last_rec
    );
    assert!(r.val_mpjpe.is_finite() && r.latent_std > 0.0);
    // The saved model loads and reports what was trained.
    let m = MotionVae::load(&out.join("model")).unwrap();
    assert_eq!(m.latent_std(), r.latent_std);
    // It carries the training data's bones (the synthetic body's thigh, say).
    let bones = m
        .bone_lengths()
        .expect("a trained VAE records bone lengths");
    let clip = &data()[0].train[0];
    let thigh =
        (clip.scene.persons[0].positions[0][4] - clip.scene.persons[0].positions[0][1]).length();
    assert!(
        (bones[4] - thigh).abs() < 0.01 * thigh,
        "{} vs {thigh}",
        bones[4]
    );
}

fn encodings(m: &MotionVae, clip: &Clip) -> Vec<f32> {
    let ws: Vec<VaeWindow> = clip
        .window_starts()
        .into_iter()
        .flat_map(|s| vae_windows(&clip.window(s), m.config.latent))
        .collect();
    let refs: Vec<&VaeWindow> = ws.iter().collect();
    let (h, f) = stack_windows(&m.stats, &refs);
    let (mu, lv) = no_grad(|| m.encode(&Ctx::eval(), &Var::constant(h), &Var::constant(f)));
    let mut v = mu.value().data().to_vec();
    v.extend_from_slice(lv.value().data());
    v
}

#[test]
fn encoding_is_invariant_to_a_rigid_motion_of_the_scene() {
    for latent in [LatentSpace::Canonical, LatentSpace::Joint] {
        let a = scene(120, 0.0, Vec3::ZERO);
        let b = scene(120, 2.1, Vec3::new(-3.0, 0.0, 5.5));
        let stats = window_stats(std::slice::from_ref(&a), latent);
        let m = MotionVae::new(VaeConfig::preset("tiny", latent).unwrap(), "tiny", stats, 3);
        let (ea, eb) = (encodings(&m, &a), encodings(&m, &b));
        let worst = ea
            .iter()
            .zip(&eb)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "{latent:?}: encodings differ by {worst}");
        // A non-rigid change (person 2 moved relative to person 1) does change the
        // joint encoding, so the comparison above can fail.
        if latent == LatentSpace::Joint {
            let mut c = a.clone();
            for p in c.scene.persons[1].positions.iter_mut() {
                for v in p.iter_mut() {
                    *v += Vec3::new(0.8, 0.0, 0.0);
                }
            }
            let ec = encodings(&m, &c);
            let d = ea
                .iter()
                .zip(&ec)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            assert!(
                d > 1e-2,
                "moving person 2 changed the joint encoding by only {d}"
            );
        }
    }
}

#[test]
fn save_load_round_trip_decodes_identically() {
    let a = scene(60, 0.0, Vec3::ZERO);
    let stats = window_stats(std::slice::from_ref(&a), LatentSpace::Canonical);
    let cfg = VaeConfig::preset("tiny", LatentSpace::Canonical).unwrap();
    let mut m = MotionVae::new(cfg, "tiny", stats, 11);
    m.set_latent_std(0.73);
    let mut lengths = [0.0; 22];
    lengths[5] = 0.41;
    m.set_bone_lengths(lengths);
    let dir = temp_dir("vae-save");
    m.save(&dir).unwrap();
    let l = MotionVae::load(&dir).unwrap();
    assert_eq!(l.config, m.config);
    assert_eq!(l.latent_std(), 0.73);
    assert_eq!(l.bone_lengths(), Some(lengths));
    assert_eq!(l.stats, m.stats);
    let z = Var::constant(Tensor::randn(&[2, cfg.latent_dim], 1));
    let h = Var::constant(Tensor::randn(&[2, 4, 262], 2));
    let y1 = no_grad(|| m.decode(&Ctx::eval(), &z, &h));
    let y2 = no_grad(|| l.decode(&Ctx::eval(), &z, &h));
    assert_eq!(y1.value().data(), y2.value().data());
    // A corrupt folder is an error naming the file, not a panic.
    std::fs::write(dir.join("model.safetensors"), b"not a checkpoint").unwrap();
    let e = MotionVae::load(&dir).err().unwrap();
    assert!(e.contains("model.safetensors"), "{e}");
}

#[test]
fn resumed_training_matches_uninterrupted_bit_for_bit() {
    let d = data();
    let full = temp_dir("vae-full");
    train(&options(&full, LatentSpace::Joint, 60), &d).unwrap();
    let split = temp_dir("vae-split");
    let mut o = options(&split, LatentSpace::Joint, 60);
    o.stop_at = Some(30);
    train(&o, &d).unwrap();
    o.stop_at = None;
    o.resume = true;
    train(&o, &d).unwrap();
    // Compare contents (the metadata's key order is not fixed, so not raw bytes).
    let load = |p: std::path::PathBuf| hint::nn::checkpoint::load(&p).unwrap();
    let (a, b) = (
        load(full.join("train.safetensors")),
        load(split.join("train.safetensors")),
    );
    assert!(a.params == b.params, "weights differ after resume");
    assert!(
        a.training == b.training,
        "optimiser/EMA/RNG state differs after resume"
    );
    let (a, b) = (
        load(full.join("model/model.safetensors")),
        load(split.join("model/model.safetensors")),
    );
    assert!(
        a.params == b.params && a.config == b.config,
        "saved models differ"
    );
}
