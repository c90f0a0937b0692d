//! Shared helpers for the data tests: synthetic motions and the real-data location.
#![allow(dead_code)]

use glam::{EulerRot, Quat, Vec3};
use hint::hint::rotations::RestSkeleton;
use hint::hint::skeleton::{Pose, J, PARENTS, REST_DIRECTIONS};
use std::path::PathBuf;

/// `../shared/data` relative to the repository root, or `HINT_DATA`; `None` (with a
/// printed message) when absent.
pub fn real_data(sub: &str) -> Option<PathBuf> {
    let base = std::env::var("HINT_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")));
    let p = base.join(sub);
    if p.exists() {
        Some(p)
    } else {
        println!("skipping: real data {} is absent", p.display());
        None
    }
}

/// SMPL-like bone lengths (metres) per child joint.
const LEN: [f32; J] = [
    0.0, 0.11, 0.11, 0.12, 0.38, 0.38, 0.13, 0.40, 0.40, 0.06, 0.14, 0.14, 0.21, 0.12, 0.12, 0.09,
    0.11, 0.11, 0.26, 0.26, 0.25, 0.25,
];

/// A rigid synthetic person walking and waving: `frames` poses, seeded by `phase`.
pub fn synthetic_motion(frames: usize, phase: f32) -> Vec<Pose> {
    let mut rest_pose = [Vec3::ZERO; J];
    for j in 1..J {
        // A slight asymmetry so no bone is exactly axis-aligned.
        let d = Vec3::from(REST_DIRECTIONS[j]) + Vec3::new(0.0, -0.05, 0.03);
        rest_pose[j] = rest_pose[PARENTS[j] as usize] + d.normalize() * LEN[j];
    }
    let rest = RestSkeleton::from_pose(&rest_pose);
    (0..frames)
        .map(|t| {
            let s = t as f32 / 30.0 + phase;
            let mut local = [Quat::IDENTITY; J];
            local[0] = Quat::from_rotation_y(0.4 * s + phase);
            for (j, l) in local.iter_mut().enumerate().skip(1) {
                let a = 0.4 * (2.0 * s + j as f32).sin();
                let b = 0.3 * (1.3 * s + 0.5 * j as f32).cos();
                *l = Quat::from_euler(EulerRot::ZXY, a, b, 0.2 * a * b);
            }
            let root = Vec3::new(
                0.5 * s.sin() + phase,
                0.95 + 0.02 * (3.0 * s).sin(),
                0.8 * s,
            );
            rest.fk(root, &local)
        })
        .collect()
}

/// A yaw about Y followed by a translation.
pub fn yaw_translate(poses: &[Pose], yaw: f32, t: Vec3) -> Vec<Pose> {
    let q = Quat::from_rotation_y(yaw);
    poses.iter().map(|p| p.map(|v| q * v + t)).collect()
}

/// A unique temporary folder under the target directory.
pub fn temp_dir(name: &str) -> PathBuf {
    let p =
        PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}
