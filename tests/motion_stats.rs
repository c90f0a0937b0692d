//! `hint::motion_stats` on synthetic motion with known answers, `hint stats` input
//! errors, and the generator's bone-length projection and data rest pose
//! (`hint::bone_projection`, `MotionCodec::rest_bones`).

use glam::{Mat3, Vec3};
use hint::autograd::Var;
use hint::hint::canonical::{H, K};
use hint::hint::conditions::{TextCondition, TEXT_DIM};
use hint::hint::denoiser::{Denoiser, DenoiserConfig};
use hint::hint::export::{write_scene, GeneratedScene, Segment};
use hint::hint::features::{D, ROT, VEL};
use hint::hint::generate::{
    rest_histories, rest_histories_for, rest_pose, Generator, MotionCodec, SampleOptions,
    REST_BONES,
};
use hint::hint::motion_stats::{pair_overlap, scene_stats, StatsAccumulator, StatsReport};
use hint::hint::motion_stats_cli::{read_generated, run, StatsArgs};
use hint::hint::skeleton::{bone_lengths, Pose, J, PARENTS};
use hint::nn::module::Ctx;
use hint::tensor::{SeededRng, Tensor};
use std::path::{Path, PathBuf};
use std::sync::Arc;

const FPS: f32 = 30.0;

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol
}

fn person(poses: &[Pose]) -> StatsReport {
    let mut acc = StatsAccumulator::default();
    acc.add_person(poses, FPS, 0.0);
    acc.report()
}

/// The rest pose moved by `offset` and turned by `yaw` about its pelvis.
fn placed(yaw: f32, offset: Vec3) -> Pose {
    let r = Mat3::from_rotation_y(yaw);
    let base = rest_pose();
    let pelvis = base[0];
    base.map(|v| r * (v - pelvis) + pelvis + offset)
}

#[test]
fn a_sliding_foot_gives_its_speed() {
    // The whole body glides at 0.5 m/s with both feet on the floor.
    let slide: Vec<Pose> = (0..31)
        .map(|t| placed(0.0, Vec3::new(0.5 * t as f32 / FPS, 0.0, 0.0)))
        .collect();
    let r = person(&slide);
    assert_eq!(r.foot_contact_share, Some(1.0));
    let v = r.foot_contact_speed.unwrap();
    assert!(close(v, 0.5, 1e-4), "{v}");
    // Vertical motion is not sliding.
    let bob: Vec<Pose> = (0..31)
        .map(|t| placed(0.0, Vec3::new(0.0, 0.001 * (t % 2) as f32, 0.0)))
        .collect();
    assert!(person(&bob).foot_contact_speed.unwrap() < 1e-6);
    // Lifted 20 cm the feet are never in contact: no sliding figure at all.
    let high: Vec<Pose> = slide.iter().map(|p| p.map(|v| v + Vec3::Y * 0.2)).collect();
    let r = person(&high);
    assert_eq!(r.foot_contact_share, Some(0.0));
    assert_eq!(r.foot_contact_speed, None);
    assert!(close(r.floor_clearance_mean.unwrap(), 0.2, 1e-5));
    assert_eq!(r.floor_penetration_mean, Some(0.0));
}

#[test]
fn a_rigid_walk_has_no_bone_drift_and_a_constant_root_height() {
    let walk: Vec<Pose> = (0..60)
        .map(|t| {
            let s = t as f32 / FPS;
            placed(0.8 * s, Vec3::new(1.2 * s, 0.0, 0.3 * s * s))
        })
        .collect();
    let r = person(&walk);
    assert!(r.bone_std_m.max < 1e-5, "{:?}", r.bone_std_m);
    assert!(r.bone_dev0_rel.max < 1e-5, "{:?}", r.bone_dev0_rel);
    let h = rest_pose()[0].y;
    assert!(close(r.root_height_mean.unwrap(), h, 1e-5));
    assert!(close(r.root_height_min.unwrap(), h, 1e-5));
    assert!(close(r.root_height_max.unwrap(), h, 1e-5));
}

#[test]
fn a_stretched_bone_gives_its_drift() {
    // The left upper arm (shoulder 16 → elbow 18, bone index 17) grows linearly from L to
    // 1.2 L over T frames; the forearm moves with the elbow and keeps its length.
    let t_n = 11;
    let base = rest_pose();
    let l = (base[18] - base[16]).length();
    let dir = (base[18] - base[16]) / l;
    let poses: Vec<Pose> = (0..t_n)
        .map(|t| {
            let grow = 0.2 * l * t as f32 / (t_n - 1) as f32;
            let mut p = base;
            for j in [18, 20] {
                p[j] += dir * grow;
            }
            p
        })
        .collect();
    let r = person(&poses);
    // Lengths L(1 + 0.2 u), u uniform on {0, 0.1, ..., 1}: std = 0.2 L · std(u).
    let u: Vec<f32> = (0..t_n).map(|t| t as f32 / (t_n - 1) as f32).collect();
    let mu = u.iter().sum::<f32>() / t_n as f32;
    let su = (u.iter().map(|x| (x - mu).powi(2)).sum::<f32>() / t_n as f32).sqrt();
    let median = 1.1 * l;
    assert!(
        close(r.bone_std_m.max, 0.2 * l * su, 1e-5),
        "{:?}",
        r.bone_std_m
    );
    assert!(close(r.bone_dev0_m.max, 0.2 * l, 1e-5));
    assert!(close(r.bone_dev0_rel.max, 0.2 * l / median, 1e-4));
    assert!(close(r.bone_std_rel.max, 0.2 * l * su / median, 1e-4));
    // One bone of 21 drifts: the mean over bones is a 21st of it.
    assert!(close(r.bone_dev0_m.mean, 0.2 * l / 21.0, 1e-5));
}

#[test]
fn skeletons_side_by_side_overlap_by_the_known_depth() {
    // B is A moved s along +X. The rest pose's left hip is at x = +0.1 and B's right hip
    // at s − 0.1 at the same height, 0.09 m spheres each: the deepest pair overlaps by
    // 0.18 − (s − 0.2) = 0.38 − s, and the closest joints (the facing sides) are s − 0.2 apart.
    let a = placed(0.0, Vec3::ZERO);
    for (s, deep) in [(0.35f32, 1.0f32), (0.37, 0.0)] {
        let b = placed(0.0, Vec3::new(s, 0.0, 0.0));
        let (closest, depth) = pair_overlap(&a, &b);
        assert!(close(closest, s - 0.2, 1e-5), "{closest}");
        assert!(close(depth, 0.38 - s, 1e-5), "s {s}: depth {depth}");
        let r = scene_stats(&[vec![a; 8], vec![b; 8]], FPS);
        assert_eq!((r.pairs, r.pair_frames), (1, 8));
        assert!(close(r.overlap_max.unwrap(), 0.38 - s, 1e-5));
        assert!(close(r.overlap_mean.unwrap(), 0.38 - s, 1e-5));
        assert!(close(r.closest_min.unwrap(), s - 0.2, 1e-5));
        assert_eq!(r.overlap_deep_share, Some(deep));
        assert!(close(r.pelvis_distance_mean.unwrap(), s, 1e-5));
    }
    // Far apart: no overlap; three persons make three pairs.
    let far = placed(0.0, Vec3::new(3.0, 0.0, 0.0));
    let farther = placed(0.0, Vec3::new(6.0, 0.0, 0.0));
    let r = scene_stats(&[vec![a; 4], vec![far; 4], vec![farther; 4]], FPS);
    assert_eq!((r.pairs, r.overlap_max), (3, Some(0.0)));
}

#[test]
fn sinking_shows_as_floor_penetration_and_a_cubic_path_as_its_jerk() {
    let sunk: Vec<Pose> = (0..10)
        .map(|t| placed(0.0, Vec3::new(0.0, -0.01 * t as f32, 0.0)))
        .collect();
    let r = person(&sunk);
    assert!(close(r.floor_penetration_mean.unwrap(), 0.045, 1e-5));
    assert!(close(r.floor_penetration_max.unwrap(), 0.09, 1e-5));
    // x = c t³ has jerk 6c everywhere; the third difference is exact for a cubic.
    let c = 0.4;
    let cubic: Vec<Pose> = (0..12)
        .map(|t| {
            let s = t as f32 / FPS;
            placed(0.0, Vec3::new(c * s * s * s, 0.0, 0.0))
        })
        .collect();
    let j = person(&cubic).jerk_mean.unwrap();
    assert!(close(j, 6.0 * c, 0.02), "{j}");
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("hint-stats-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}

#[test]
fn generated_folders_read_back_without_flooring() {
    let dir = temp_dir("read");
    // Person 2 sinks 3 cm below the floor: the reader must not lift it back.
    let mut persons = rest_histories(2, 0.7);
    for p in persons[1].iter_mut() {
        *p = p.map(|v| v - Vec3::Y * 0.03);
    }
    let scene = GeneratedScene {
        persons: persons.clone(),
        fps: 20.0,
        segments: vec![Segment {
            caption: "stand".into(),
            start: 0,
            end: H + 1,
        }],
    };
    write_scene(&dir, &scene).unwrap();
    let g = read_generated(&dir).unwrap();
    assert_eq!(g.fps, 20.0);
    assert_eq!(g.persons.len(), 2);
    for (a, b) in g.persons.iter().flatten().zip(persons.iter().flatten()) {
        for j in 0..J {
            assert!((a[j] - b[j]).length() < 1e-5);
        }
    }
    let r = scene_stats(&g.persons, g.fps);
    assert!(close(r.floor_penetration_max.unwrap(), 0.03, 1e-5));
    // The command runs on it and writes JSON with one column.
    let json = dir.join("stats.json");
    run(StatsArgs {
        dirs: vec![dir.clone()],
        data: vec![],
        split: "all".into(),
        json: Some(json.clone()),
    })
    .unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 1);
    assert_eq!(v[0]["stats"]["pairs"], 1);
    std::fs::remove_dir_all(&dir).ok();
}

fn args(dirs: Vec<PathBuf>, data: Vec<PathBuf>, split: &str) -> StatsArgs {
    StatsArgs {
        dirs,
        data,
        split: split.into(),
        json: None,
    }
}

#[test]
fn bad_inputs_are_errors_naming_the_input() {
    let err = |a: StatsArgs| run(a).expect_err("expected an error");
    assert!(err(args(vec![], vec![], "all")).contains("--data"));
    let missing = temp_dir("missing");
    assert!(err(args(vec![missing.clone()], vec![], "all")).contains("scene.json"));
    assert!(err(args(vec![], vec![missing.clone()], "all")).contains(&*missing.to_string_lossy()));
    let dir = temp_dir("bad");
    std::fs::create_dir_all(&dir).unwrap();
    let meta = dir.join("scene.json");
    std::fs::write(&meta, "{\"persons\": 2}").unwrap();
    let e = err(args(vec![dir.clone()], vec![], "all"));
    assert!(e.contains("scene.json") && e.contains("fps"), "{e}");
    std::fs::write(&meta, "{\"fps\": 30, \"persons\": 2}").unwrap();
    let e = err(args(vec![dir.clone()], vec![], "all"));
    assert!(e.contains("person1.npy"), "{e}");
    // A motion array of the wrong width.
    hint::hint::io::npy::write_npy_f32(&dir.join("person1.npy"), &[3, 10], &[0.0; 30]).unwrap();
    let e = err(args(vec![dir.clone()], vec![], "all"));
    assert!(e.contains("person1.npy") && e.contains("[3, 10]"), "{e}");
    let e = err(args(vec![], vec![dir.clone()], "sideways"));
    assert!(e.contains("--split"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Ground-truth figures of the CMU interaction takes (`HINT_DATA` or ../shared/data):
/// mocap through forward kinematics keeps its bones, and the loaders floor each person.
#[test]
fn cmu_ground_truth_keeps_its_bones() {
    let base = std::env::var("HINT_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let data = base.join("cmu-interaction");
    if !data.is_dir() {
        println!("skipped: {} is absent", data.display());
        return;
    }
    let dir = temp_dir("gt");
    let json = dir.join("gt.json");
    let mut a = args(vec![], vec![data], "all");
    a.json = Some(json.clone());
    run(a).unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let s = &v[0]["stats"];
    println!("{s}");
    assert!(s["bone_std_rel"]["max"].as_f64().unwrap() < 0.01);
    assert_eq!(s["floor_penetration_max"].as_f64(), Some(0.0));
    let h = s["root_height_mean"].as_f64().unwrap();
    assert!((0.7..1.1).contains(&h), "{h}");
    std::fs::remove_dir_all(&dir).ok();
}

// ---- The generator's bone-length projection ----

const DZ: usize = 8;

/// A codec whose decoder takes the last history frame, stretches every bone by 2 %
/// about the pelvis and walks it forward (with a sideways drift set by the latent, so
/// the sampler's seed shows in the output); identity normalisation.
struct StretchCodec {
    mean: Vec<f32>,
    std: Vec<f32>,
    bones: Option<[f32; J]>,
}

impl StretchCodec {
    fn new(bones: Option<[f32; J]>) -> StretchCodec {
        StretchCodec {
            mean: vec![0.0; D],
            std: vec![1.0; D],
            bones,
        }
    }
}

impl MotionCodec for StretchCodec {
    fn latent_dim(&self) -> usize {
        DZ
    }
    fn latent_std(&self) -> f32 {
        1.0
    }
    fn encode(&self, _: &Ctx, _history: &Var, future: &Var) -> (Var, Var) {
        let b = future.shape()[0];
        let zeros = Var::constant(Tensor::full(&[b, DZ], 0.0));
        (zeros.clone(), zeros)
    }
    fn decode(&self, _: &Ctx, z: &Var, history: &Var) -> Var {
        let b = z.shape()[0];
        let (z, h) = (z.value(), history.value());
        let mut out = vec![0.0f32; b * K * D];
        for r in 0..b {
            let last = &h.data()[(r * H + H - 1) * D..(r * H + H) * D];
            let pelvis = Vec3::from_slice(&last[0..3]);
            let side = 0.01 * z.data()[r * DZ].tanh();
            let frame = |k: usize| -> Vec<Vec3> {
                let shift = Vec3::new(side, 0.0, 0.02) * (k + 1) as f32;
                (0..J)
                    .map(|j| {
                        let p = Vec3::from_slice(&last[j * 3..j * 3 + 3]);
                        pelvis + (p - pelvis) * 1.02 + shift
                    })
                    .collect()
            };
            for k in 0..K {
                let row = &mut out[(r * K + k) * D..(r * K + k + 1) * D];
                let (p, q) = (frame(k), frame(k + 1));
                for j in 0..J {
                    row[j * 3..j * 3 + 3].copy_from_slice(&p[j].to_array());
                    row[VEL + j * 3..VEL + j * 3 + 3].copy_from_slice(&(q[j] - p[j]).to_array());
                }
                row[ROT..].copy_from_slice(&last[ROT..]);
            }
        }
        Var::constant(Tensor::from_vec(out, &[b, K, D]))
    }
    fn stats(&self) -> (&[f32], &[f32]) {
        (&self.mean, &self.std)
    }
    fn rest_bones(&self) -> Option<[f32; J]> {
        self.bones
    }
}

fn text() -> Arc<TextCondition> {
    let mut rng = SeededRng::new(1);
    Arc::new(TextCondition {
        words: Tensor::from_vec(rng.normal_vec(3 * TEXT_DIM), &[3, TEXT_DIM]),
        sentence: rng.normal_vec(TEXT_DIM),
    })
}

fn rollout(model: &Denoiser, codec: &StretchCodec, project: bool, seed: u64) -> Vec<Vec<Pose>> {
    let hist = rest_histories_for(codec, 2, 0.7).unwrap();
    let mut g = Generator::new(
        model,
        codec,
        &hist,
        text(),
        96,
        SampleOptions::default(),
        seed,
    )
    .unwrap();
    g.set_bone_projection(project);
    let mut out: Vec<Vec<Pose>> = g.initial_frames().to_vec();
    for _ in 0..6 {
        for (o, p) in out.iter_mut().zip(g.next_window().poses) {
            o.extend(p);
        }
    }
    out
}

#[test]
fn projection_removes_compounding_bone_drift_deterministically() {
    let model = Denoiser::new(DenoiserConfig::preset("tiny", DZ).unwrap(), 3);
    let codec = StretchCodec::new(None);
    let free = scene_stats(&rollout(&model, &codec, false, 5), FPS);
    let fixed_a = rollout(&model, &codec, true, 5);
    let fixed = scene_stats(&fixed_a, FPS);
    println!(
        "max relative |len − len0|: free {:.4}, projected {:.2e}",
        free.bone_dev0_rel.max, fixed.bone_dev0_rel.max
    );
    // Six windows of 2 % each compound to 1.02⁶ − 1 ≈ 12.6 % on the last frame.
    assert!(free.bone_dev0_m.max > 0.1 * 0.38, "{:?}", free.bone_dev0_m);
    assert!(fixed.bone_dev0_rel.max < 1e-4, "{:?}", fixed.bone_dev0_rel);
    assert!(fixed.bone_std_m.max < 1e-5);
    // The corrected motion still walks as decoded (about 2 cm per frame forward).
    let p = &fixed_a[0];
    let walked = (p[p.len() - 1][0] - p[H - 1][0]).length();
    assert!(walked > 0.02 * 6.0 * K as f32 * 0.9, "{walked}");
    assert_eq!(
        fixed_a,
        rollout(&model, &codec, true, 5),
        "same seed, same bits"
    );
    assert_ne!(
        fixed_a,
        rollout(&model, &codec, true, 6),
        "the seed matters"
    );
}

#[test]
fn rest_history_stands_on_the_codecs_bones() {
    let mut bones = REST_BONES;
    bones[4] = 0.42;
    bones[5] = 0.42;
    bones[18] = 0.29;
    let with = rest_histories_for(&StretchCodec::new(Some(bones)), 3, 0.7).unwrap();
    for p in with.iter().flatten() {
        let got = bone_lengths(p);
        for j in 1..J {
            assert!((got[j - 1] - bones[j]).abs() < 1e-5, "joint {j}");
        }
        let low = p.iter().map(|v| v.y).fold(f32::INFINITY, f32::min);
        assert!(low.abs() < 1e-6);
    }
    let without = rest_histories_for(&StretchCodec::new(None), 3, 0.7).unwrap();
    assert_eq!(without, rest_histories(3, 0.7));
    let mut bad = REST_BONES;
    bad[7] = f32::NAN;
    let e = rest_histories_for(&StretchCodec::new(Some(bad)), 2, 0.7).unwrap_err();
    assert!(e.contains("joint 7"), "{e}");
    assert_eq!(PARENTS[7], 4);
}

#[test]
fn a_steady_walk_gives_its_root_speed() {
    // 1.5 m/s along a diagonal, with a vertical bob that must not count.
    let dir = Vec3::new(0.6, 0.0, 0.8);
    let walk: Vec<Pose> = (0..45)
        .map(|t| {
            let s = t as f32 / FPS;
            placed(0.3, dir * (1.5 * s) + Vec3::Y * (0.02 * (9.0 * s).sin()))
        })
        .collect();
    let r = person(&walk);
    assert!(
        close(r.root_speed_mean.unwrap(), 1.5, 1e-3),
        "{:?}",
        r.root_speed_mean
    );
    let still = person(&vec![placed(0.0, Vec3::ZERO); 10]);
    assert_eq!(still.root_speed_mean, Some(0.0));
}

#[test]
fn jerk_is_split_at_the_window_seams() {
    // Standing still, with a 5 cm jump at every seam (frames 4, 20, 36 start windows):
    // every stencil inside a window sees no motion, every stencil across a seam sees it.
    let (h, k) = (4, 16);
    let poses: Vec<Pose> = (0..h + 3 * k)
        .map(|t| {
            let jumps = if t < h { 0 } else { 1 + (t - h) / k };
            placed(0.0, Vec3::new(0.05 * jumps as f32, 0.0, 0.0))
        })
        .collect();
    let mut acc = hint::hint::motion_stats::StatsAccumulator::default();
    acc.add_seams(&poses, FPS, h, k);
    let r = acc.report();
    // Inside the windows only rounding noise remains (the seam figure is ~10⁷ times larger).
    assert!(
        r.jerk_within_mean.unwrap() < 1e-2,
        "{:?}",
        r.jerk_within_mean
    );
    // A unit step seen by the stencil at each of its 3 offsets gives |Δ³| = 1, 2, 1 (× 5 cm).
    let want = 0.05 * (1.0 + 2.0 + 1.0) / 3.0 * FPS.powi(3);
    assert!(
        close(r.jerk_seam_mean.unwrap(), want, 1e-2 * want),
        "{:?}",
        r.jerk_seam_mean
    );
}
