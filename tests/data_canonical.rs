//! Canonicalized Latent Space inputs on real clips (paper §3.2, Eq. 4, Eq. 6):
//! invariance to a rigid yaw + translation of the whole scene, composition of relative
//! transforms, partner histories, and mirror equivariance of the windows.

mod data_support;
use data_support as common;

use glam::Vec3;
use hint::hint::canonical::{Rigid, H};
use hint::hint::dataset::Clip;
use hint::hint::features::{features_in_frame, mirror_features, D};
use hint::hint::io::bvh_pairs::PairsDescription;
use hint::hint::skeleton::{PersonMotion, Scene};

/// The first take of each real dataset, cut to `frames` frames; plus a third person
/// (person 1 a second later, moved aside) so three-way composition can be tested.
fn real_scenes(frames: usize) -> Vec<Scene> {
    let Some(root) = common::real_data("") else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for (dir, take) in [("cmu-salsa", 8), ("cmu-interaction", 0)] {
        let d = PairsDescription::detect(&root.join(dir)).unwrap();
        let mut s = d.load_take(&root.join(dir), &d.takes[take]).unwrap();
        let n = frames.min(s.frames() - 30);
        let third: Vec<_> = s.persons[0].positions[30..30 + n]
            .iter()
            .map(|p| p.map(|v| v + Vec3::new(1.5, 0.0, -0.7)))
            .collect();
        for p in s.persons.iter_mut() {
            p.positions.truncate(n);
        }
        s.persons.push(PersonMotion::from_positions(third));
        out.push(s);
    }
    out
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn rigid_yaw_and_translation_of_the_scene_change_nothing_canonical() {
    let mut rng = hint::tensor::SeededRng::new(7);
    for scene in real_scenes(101) {
        let clip = Clip::new(scene.clone());
        for trial in 0..3 {
            let yaw = rng.uniform() * std::f32::consts::TAU;
            let shift = Vec3::new(rng.uniform() * 10.0 - 5.0, 0.0, rng.uniform() * 10.0 - 5.0);
            let mut moved = scene.clone();
            for p in moved.persons.iter_mut() {
                p.positions = common::yaw_translate(&p.positions, yaw, shift);
            }
            let moved = Clip::new(moved);
            let mut worst = (0.0f32, 0.0f32);
            for s in clip.window_starts() {
                let (a, b) = (clip.window(s), moved.window(s));
                for i in 0..a.persons.len() {
                    worst.0 = worst
                        .0
                        .max(max_abs(&a.persons[i].features, &b.persons[i].features));
                    for j in 0..a.persons.len() {
                        worst.1 = worst.1.max(a.relative[i][j].max_diff(&b.relative[i][j]));
                        worst.0 = worst
                            .0
                            .max(max_abs(&a.partner_history[i][j], &b.partner_history[i][j]));
                    }
                }
            }
            println!("{} trial {trial}: yaw {yaw:.2} shift {shift:?}: max feature change {:.2e}, max relative-transform change {:.2e}", scene.id, worst.0, worst.1);
            assert!(
                worst.0 < 2e-4 && worst.1 < 2e-5,
                "{}: canonical inputs moved: {worst:?}",
                scene.id
            );
        }
        // The check can fail: the world transforms themselves do move.
        let moved_t = {
            let mut m = scene.clone();
            for p in m.persons.iter_mut() {
                p.positions = common::yaw_translate(&p.positions, 1.0, Vec3::new(2.0, 0.0, 0.0));
            }
            Clip::new(m).window(0).persons[0].transform
        };
        assert!(clip.window(0).persons[0].transform.max_diff(&moved_t) > 0.1);
    }
}

#[test]
fn relative_transforms_compose_and_reproduce_partner_histories() {
    for scene in real_scenes(101) {
        let clip = Clip::new(scene.clone());
        let n = scene.persons.len();
        assert!(n >= 3);
        for s in clip.window_starts() {
            let w = clip.window(s);
            for i in 0..n {
                assert!(w.relative[i][i].max_diff(&Rigid::IDENTITY) < 1e-6);
                for j in 0..n {
                    for k in 0..n {
                        let composed = w.relative[i][j].compose(&w.relative[j][k]);
                        assert!(
                            composed.max_diff(&w.relative[i][k]) < 1e-5,
                            "{i}<-{j}<-{k} at {s}"
                        );
                    }
                    // Eq. 6 against an independent route: j's world frames moved by i's
                    // canonical transform, features recomputed there.
                    let world = &scene.persons[j].positions[s..s + H + 1];
                    let seen = w.persons[i].transform.apply_poses(world);
                    let rots = &clip.rotations[j][s..s + H + 1];
                    let direct = features_in_frame(&seen, rots);
                    let e = max_abs(&w.partner_history[i][j], &direct);
                    assert!(e < 1e-4, "partner history {j} in {i}'s frame off by {e}");
                }
            }
        }
    }
}

#[test]
fn windows_of_a_mirrored_clip_are_mirrored_windows() {
    for scene in real_scenes(61) {
        let clip = Clip::new(scene.clone());
        let mirrored = clip.mirrored();
        // Rotations derived from mirrored positions equal the 6D mirror rule applied to
        // the original rotations: the IK definition is mirror-equivariant.
        let rederived = Clip::new(mirrored.scene.clone());
        let mut worst_rot = 0.0f32;
        for (a, b) in rederived.rotations.iter().zip(&mirrored.rotations) {
            for (x, y) in a.iter().zip(b) {
                worst_rot = worst_rot.max(max_abs(x, y));
            }
        }
        assert!(
            worst_rot < 1e-4,
            "{}: IK rotations are not mirror-equivariant: {worst_rot}",
            scene.id
        );
        for s in clip.window_starts() {
            let (a, b) = (clip.window(s), mirrored.window(s));
            for i in 0..a.persons.len() {
                let e = max_abs(
                    &mirror_features(&a.persons[i].features),
                    &b.persons[i].features,
                );
                assert!(e < 2e-4, "{} window {s} person {i}: {e}", scene.id);
            }
        }
        // Mirroring is not the identity on these windows (the test can fail).
        let w = clip.window(0);
        assert!(
            max_abs(
                &mirror_features(&w.persons[0].features),
                &w.persons[0].features
            ) > 1e-2
        );
        assert_eq!(w.persons[0].features.len() % D, 0);
    }
}
