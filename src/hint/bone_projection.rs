//! The bone-length projection of generated windows (a post-process beside the paper;
//! [`crate::hint::generate`]'s module docs say why): each decoded frame is rebuilt in
//! kinematic order with the person's own bone lengths and the decoded bone directions,
//! then lifted or lowered so that its lowest joint keeps its decoded height, and the
//! velocity channels are recomputed from the corrected positions.
//!
//! Why the vertical shift: rebuilding from the pelvis alone moves every error of the
//! decoded leg lengths into the feet. A decoder whose legs come out shorter than the
//! start pose's then pushes the corrected feet through the floor: on an early model
//! started from a ground-truth history (`hint stats`, 300 frames), the pelvis-anchored
//! rebuild sank the lowest joint 8.5 cm below the floor on average (0.01 cm decoded),
//! the floor-anchored one 0.01 cm, with the pelvis height back at the data's (0.91 m).
//! Ground contact is what the data pin down best (the features' contact labels and
//! the floor at `y = 0`), so the rebuild keeps it and lets the pelvis height follow
//! the skeleton; the horizontal placement still hangs from the decoded pelvis.

// Joint indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::features::{D, VEL};
use crate::hint::skeleton::{Pose, J, PARENTS, REST_DIRECTIONS};
use glam::Vec3;

/// Per joint, the length of the bone from its parent (index 0 = 0), metres.
pub fn parent_bone_lengths(pose: &Pose) -> [f32; J] {
    let mut out = [0.0; J];
    for j in 1..J {
        out[j] = (pose[j] - pose[PARENTS[j] as usize]).length();
    }
    out
}

/// The bone-length projection of one person's `[T, D]` de-normalised frames, in place
/// (module docs): joints are rebuilt parents first, each bone with its decoded
/// direction (the rest direction [`REST_DIRECTIONS`] where the decoded bone has no
/// length) and the length `bones[j]` (per joint, from its parent) from the decoded
/// pelvis; then the frame moves vertically so that its lowest joint is as high as the
/// decoded frame's lowest joint (module docs). Velocities are recomputed as `p(t+1) − p(t)` from the corrected positions; the last
/// frame's successor is its decoded position plus its decoded velocity, projected the
/// same way. Rotations and contacts are left alone.
pub fn project_bone_lengths(frames: &mut [f32], bones: &[f32; J]) {
    assert!(
        frames.len().is_multiple_of(D),
        "project_bone_lengths: {} values are not rows of {D}",
        frames.len()
    );
    let project = |raw: &Pose| -> Pose {
        let mut out = *raw;
        for j in 1..J {
            let parent = PARENTS[j] as usize;
            let d = raw[j] - raw[parent];
            let dir = if d.length_squared() > 1e-16 {
                d.normalize()
            } else {
                Vec3::from_array(REST_DIRECTIONS[j])
            };
            out[j] = out[parent] + dir * bones[j];
        }
        let lowest = |p: &Pose| p.iter().map(|v| v.y).fold(f32::INFINITY, f32::min);
        let lift = lowest(raw) - lowest(&out);
        for v in out.iter_mut() {
            v.y += lift;
        }
        out
    };
    let read = |row: &[f32], at: usize| -> Pose {
        let mut p = [Vec3::ZERO; J];
        for j in 0..J {
            p[j] = Vec3::from_slice(&row[at + j * 3..at + j * 3 + 3]);
        }
        p
    };
    let mut fixed: Vec<Pose> = frames
        .chunks_exact(D)
        .map(|row| project(&read(row, 0)))
        .collect();
    if let Some(last) = frames.chunks_exact(D).last() {
        let (p, v) = (read(last, 0), read(last, VEL));
        let mut next = p;
        for j in 0..J {
            next[j] += v[j];
        }
        fixed.push(project(&next));
    }
    for (t, row) in frames.chunks_exact_mut(D).enumerate() {
        for j in 0..J {
            row[j * 3..j * 3 + 3].copy_from_slice(&fixed[t][j].to_array());
            let v = fixed[t + 1][j] - fixed[t][j];
            row[VEL + j * 3..VEL + j * 3 + 3].copy_from_slice(&v.to_array());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::features::features_in_frame;
    use crate::hint::generate::rest_pose;
    use crate::tensor::SeededRng;

    /// Stretched, noisy frames come back with the target lengths, the decoded bone
    /// directions, the pelvis's horizontal place and the lowest joint's height unchanged,
    /// and velocities that difference the positions.
    #[test]
    fn projection_sets_lengths_keeps_directions_and_rebuilds_velocities() {
        let mut rng = SeededRng::new(4);
        let rest = rest_pose();
        let poses: Vec<Pose> = (0..7)
            .map(|t| {
                rest.map(|v| {
                    let n = rng.normal_vec(3);
                    v * (1.0 + 0.05 * t as f32) + Vec3::new(n[0], n[1], n[2]) * 0.03
                })
            })
            .collect();
        let mut frames = features_in_frame(&poses, &[]);
        let before = frames.clone();
        let bones = parent_bone_lengths(&rest);
        project_bone_lengths(&mut frames, &bones);
        let pos = |f: &[f32], t: usize, j: usize, at: usize| {
            Vec3::from_slice(&f[t * D + at + j * 3..t * D + at + j * 3 + 3])
        };
        let rows = frames.len() / D;
        assert_eq!(rows, 6);
        for t in 0..rows {
            let (new, old) = (pos(&frames, t, 0, 0), pos(&before, t, 0, 0));
            assert_eq!((new.x, new.z), (old.x, old.z));
            let lowest = |f: &[f32]| (0..J).map(|j| pos(f, t, j, 0).y).fold(f32::MAX, f32::min);
            assert!((lowest(&frames) - lowest(&before)).abs() < 1e-6, "t {t}");
            for j in 1..J {
                let p = PARENTS[j] as usize;
                let new = pos(&frames, t, j, 0) - pos(&frames, t, p, 0);
                let old = pos(&before, t, j, 0) - pos(&before, t, p, 0);
                assert!((new.length() - bones[j]).abs() < 1e-5, "t {t} joint {j}");
                assert!(new.normalize().dot(old.normalize()) > 1.0 - 1e-5);
            }
            for j in 0..J {
                let v = pos(&frames, t, j, VEL);
                let expect = if t + 1 < rows {
                    pos(&frames, t + 1, j, 0) - pos(&frames, t, j, 0)
                } else {
                    // The successor of the last frame: decoded position + velocity, projected.
                    let mut next = [Vec3::ZERO; J];
                    for k in 0..J {
                        next[k] = pos(&before, t, k, 0) + pos(&before, t, k, VEL);
                    }
                    let mut f = features_in_frame(&[next, next], &[]);
                    project_bone_lengths(&mut f, &bones);
                    pos(&f, 0, j, 0) - pos(&frames, t, j, 0)
                };
                assert!((v - expect).length() < 1e-5, "t {t} joint {j}");
            }
        }
        // Rotations and contacts are untouched.
        for t in 0..rows {
            assert_eq!(
                frames[t * D + 132..(t + 1) * D],
                before[t * D + 132..(t + 1) * D]
            );
        }
    }
}
