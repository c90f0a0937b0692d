//! The README's first command: `hint generate` with the model that ships in
//! `models/cmu-small/`, parsed and run exactly as the command line does. The output must
//! be complete, finite, reproducible for a seed, and physically plausible: people stand
//! (pelvis at a human height, nobody deep in the floor), keep their bone lengths, and
//! the caption changes what they do. The text encoder comes from its usual places; the
//! test prints a notice and passes when it is absent.

mod data_support;

use clap::Parser;
use data_support::temp_dir;
use hint::hint::generate_cli::{run, GenerateArgs, DEFAULT_MODEL};
use hint::hint::motion_stats::scene_stats;
use hint::hint::motion_stats_cli::read_generated;
use hint::hint::text::fetch;
use std::path::Path;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    args: GenerateArgs,
}

fn generate(out: &Path, text: &str, persons: usize, seed: u64) {
    let p = persons.to_string();
    let s = seed.to_string();
    let argv = [
        "generate",
        "--text",
        text,
        "--frames",
        "64",
        "--persons",
        &p,
        "--seed",
        &s,
        "--out",
        out.to_str().unwrap(),
    ];
    run(Cli::parse_from(argv).args).unwrap();
}

#[test]
fn the_shipped_model_generates_plausible_reproducible_scenes() {
    if let Err(e) = fetch::locate(None, false) {
        println!("skipping: no text encoder ({e})");
        return;
    }
    // The default model path is relative to the repository root, where cargo runs tests.
    assert!(
        Path::new(DEFAULT_MODEL)
            .join("denoiser.safetensors")
            .is_file(),
        "{DEFAULT_MODEL} is missing: the README's first command needs it"
    );
    let root = temp_dir("shipped");
    let (a, b) = (root.join("a"), root.join("b"));
    generate(&a, "salsa dance", 2, 3);
    generate(&b, "salsa dance", 2, 3);
    for f in [
        "person1.npy",
        "person2.npy",
        "person1.bvh",
        "viewer.html",
        "scene.json",
    ] {
        let x = std::fs::read(a.join(f)).unwrap();
        assert!(!x.is_empty(), "{f} is empty");
        assert_eq!(
            x,
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs for one seed"
        );
    }
    let scene = read_generated(&a).unwrap();
    assert_eq!(scene.persons.len(), 2);
    assert_eq!(
        scene.windows,
        Some((4, 16)),
        "scene.json records the window layout"
    );
    let r = scene_stats(&scene.persons, scene.fps);
    assert!(r.frames >= 2 * 64, "{} frames", r.frames);
    let h = r.root_height_mean.unwrap();
    assert!((0.7..1.2).contains(&h), "mean pelvis height {h} m");
    assert!(r.floor_penetration_max.unwrap() < 0.05, "{r:?}");
    assert!(
        r.bone_std_rel.max < 1e-4,
        "bones drift: {:?}",
        r.bone_std_rel
    );
    assert!(r.jerk_mean.unwrap().is_finite());

    // Three persons from the same two-person model, and another caption that moves them
    // differently (the text steers: the mean per-frame joint distance between the two
    // scenes is far above what changing nothing gives, 0).
    let c = root.join("c");
    generate(&c, "A pulls B; B resists", 3, 3);
    let three = read_generated(&c).unwrap();
    assert_eq!(three.persons.len(), 3);
    let d = root.join("d");
    generate(&d, "run, scramble for last seat", 2, 3);
    let other = read_generated(&d).unwrap();
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for (pa, pb) in scene.persons.iter().zip(&other.persons) {
        // The first H frames are the shared rest history.
        for (fa, fb) in pa.iter().zip(pb).skip(4) {
            for (ja, jb) in fa.iter().zip(fb) {
                sum += (*ja - *jb).length() as f64;
                n += 1;
            }
        }
    }
    let mean = sum / n as f64;
    assert!(
        mean > 0.05,
        "two captions give nearly the same motion ({mean} m)"
    );
}
