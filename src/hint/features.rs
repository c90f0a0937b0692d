//! InterHuman's 262-d per-person motion representation (paper §4, METHOD-NOTES §3.2)
//! and person 2 moved into person 1's frame (METHOD-NOTES §3.3).
//!
//! Layout of one feature frame (D = 262):
//! `[ positions 22×3 (0..66) | velocities 22×3 (66..132) | rotations 21×6 (132..258) |
//!    foot contacts (258..262: left ankle, left foot, right ankle, right foot) ]`.
//! A motion of T position frames gives T − 1 feature frames (velocity of frame t is
//! `p[t+1] − p[t]`), stored row-major as `[T − 1, 262]` in a `Vec<f32>`.
//!
//! Internally positions are Y-up metres; InterHuman's files are Z-up and go through
//! [`zup_to_yup`] first.

// Joint and feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::skeleton::{mirror_joint, Pose, FACE_JOINTS, J, LEFT_FOOT, RIGHT_FOOT};
use glam::{Quat, Vec3};

/// Feature width.
pub const D: usize = 262;
/// Offset of the velocity block.
pub const VEL: usize = 66;
/// Offset of the rotation block.
pub const ROT: usize = 132;
/// Offset of the foot-contact block.
pub const CONTACT: usize = 258;
/// Squared per-frame displacement below which a foot may be in contact.
pub const CONTACT_VEL2: f32 = 0.001;
/// Height thresholds (ankle, foot) for a contact, metres.
pub const CONTACT_HEIGHT: [f32; 2] = [0.12, 0.05];

/// InterHuman's Z-up to hint's Y-up: `(x, y, z) → (x, z, −y)`.
pub fn zup_to_yup(v: Vec3) -> Vec3 {
    Vec3::new(v.x, v.z, -v.y)
}

/// Inverse of [`zup_to_yup`].
pub fn yup_to_zup(v: Vec3) -> Vec3 {
    Vec3::new(v.x, -v.z, v.y)
}

/// InterGen's `between(v0, v1)`: `normalize([|v0||v1| + v0·v1, v0 × v1])` as a glam
/// quaternion. For opposite vectors that formula is 0/0; we return the half turn about
/// an axis perpendicular to `v0` (about Y for horizontal vectors), where InterGen gives NaN.
pub fn qbetween(v0: Vec3, v1: Vec3) -> Quat {
    let c = v0.cross(v1);
    let w = (v0.length_squared() * v1.length_squared()).sqrt() + v0.dot(v1);
    let q = Quat::from_xyzw(c.x, c.y, c.z, w);
    if q.length_squared() < 1e-12 * (v0.length_squared() * v1.length_squared()).max(1e-30) {
        // The part of Y perpendicular to v0 (Y itself for horizontal v0).
        let n = v0.normalize_or_zero();
        let axis = (Vec3::Y - n * n.y).normalize_or_zero();
        let axis = if axis == Vec3::ZERO {
            n.any_orthonormal_vector()
        } else {
            axis
        };
        return Quat::from_axis_angle(axis, std::f32::consts::PI);
    }
    q.normalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn qbetween_handles_opposite_vectors() {
        for v in [Vec3::NEG_Z, Vec3::new(0.6, 0.0, -0.8), Vec3::X] {
            let q = qbetween(v, -v);
            assert!(q.is_finite());
            assert!((q * v + v).length() < 1e-5, "{v:?}");
        }
        let q = qbetween(Vec3::NEG_Z, Vec3::Z);
        assert!(
            (q * Vec3::Y - Vec3::Y).length() < 1e-6,
            "a yaw for horizontal vectors"
        );
    }
}

/// Facing direction of a pose: `normalize(up × normalize(r_hip − l_hip))`, horizontal.
pub fn facing(pose: &Pose) -> Vec3 {
    let across = (pose[FACE_JOINTS[0]] - pose[FACE_JOINTS[1]]).normalize_or_zero();
    Vec3::Y.cross(across).normalize_or_zero()
}

/// Result of processing one person (METHOD-NOTES §3.2).
#[derive(Clone, Debug)]
pub struct ProcessedPerson {
    /// `[T − 1, 262]` features, row-major.
    pub features: Vec<f32>,
    /// The facing quaternion applied to all frames (turns the frame-0 facing onto +Z).
    pub root_quat: Quat,
    /// Frame-0 pelvis position with y = 0 (before the rotation), Y-up.
    pub root_xz: Vec3,
}

/// Steps 5–7 of §3.2 for positions already in the target frame: velocities, contacts
/// and the concatenation. `rotations` (one 126-block per frame) may be empty, which
/// zero-fills the rotation block. Returns `[T − 1, 262]`.
pub fn features_in_frame(positions: &[Pose], rotations: &[[f32; 126]]) -> Vec<f32> {
    let t_out = positions.len().saturating_sub(1);
    let mut out = vec![0.0f32; t_out * D];
    for t in 0..t_out {
        let row = &mut out[t * D..(t + 1) * D];
        let (p, q) = (&positions[t], &positions[t + 1]);
        for j in 0..J {
            row[j * 3..j * 3 + 3].copy_from_slice(&p[j].to_array());
            row[VEL + j * 3..VEL + j * 3 + 3].copy_from_slice(&(q[j] - p[j]).to_array());
        }
        if let Some(r) = rotations.get(t) {
            row[ROT..CONTACT].copy_from_slice(r);
        }
        let feet = [LEFT_FOOT[0], LEFT_FOOT[1], RIGHT_FOOT[0], RIGHT_FOOT[1]];
        for (k, &j) in feet.iter().enumerate() {
            let v2 = (q[j] - p[j]).length_squared();
            let h = p[j].y;
            row[CONTACT + k] = f32::from(v2 < CONTACT_VEL2 && h < CONTACT_HEIGHT[k % 2]);
        }
    }
    out
}

/// InterGen's per-person processing of Y-up positions: floor at this person's lowest
/// joint, frame-0 pelvis xz at the origin, frame-0 facing turned onto +Z, then
/// [`features_in_frame`].
pub fn process_person(positions: &[Pose], rotations: &[[f32; 126]]) -> ProcessedPerson {
    let low = positions
        .iter()
        .flat_map(|p| p.iter().map(|v| v.y))
        .fold(f32::INFINITY, f32::min);
    let Some(first) = positions.first() else {
        return ProcessedPerson {
            features: Vec::new(),
            root_quat: Quat::IDENTITY,
            root_xz: Vec3::ZERO,
        };
    };
    let root_xz = Vec3::new(first[0].x, 0.0, first[0].z);
    let across = (first[FACE_JOINTS[0]] - first[FACE_JOINTS[1]]).normalize_or_zero();
    let forward = Vec3::Y.cross(across).normalize_or_zero();
    let root_quat = if forward == Vec3::ZERO {
        Quat::IDENTITY
    } else {
        qbetween(forward, Vec3::Z)
    };
    let moved: Vec<Pose> = positions
        .iter()
        .map(|p| {
            let mut o = *p;
            for v in o.iter_mut() {
                *v = root_quat * Vec3::new(v.x - root_xz.x, v.y - low, v.z - root_xz.z);
            }
            o
        })
        .collect();
    ProcessedPerson {
        features: features_in_frame(&moved, rotations),
        root_quat,
        root_xz,
    }
}

/// The relative transform of §3.3: `[a, dx, dz]` with `a` the half-angle of the yaw
/// quaternion `r_rel = q2 ⊗ q1⁻¹` and `(dx, dz)` the frame-0 pelvis offset of person 2
/// from person 1 expressed in person 1's canonical frame.
pub fn relative_angle_xz(p1: &ProcessedPerson, p2: &ProcessedPerson) -> [f32; 3] {
    let r = p2.root_quat * p1.root_quat.inverse();
    let a = r.y.atan2(r.w);
    let d = p1.root_quat * (p2.root_xz - p1.root_xz);
    [a, d.x, d.z]
}

/// Moves a `[T, 262]` feature block of person 2 into person 1's frame with `rel` from
/// [`relative_angle_xz`]: positions rotated by `r_rel⁻¹` then shifted by `(dx, 0, dz)`,
/// velocities rotated only; rotations and contacts unchanged.
pub fn move_into_frame(features: &mut [f32], rel: [f32; 3]) {
    let q = Quat::from_xyzw(0.0, rel[0].sin(), 0.0, rel[0].cos()).inverse();
    for row in features.chunks_exact_mut(D) {
        for j in 0..J {
            let p = q * Vec3::from_slice(&row[j * 3..j * 3 + 3]);
            row[j * 3] = p.x + rel[1];
            row[j * 3 + 1] = p.y;
            row[j * 3 + 2] = p.z + rel[2];
            let v = q * Vec3::from_slice(&row[VEL + j * 3..VEL + j * 3 + 3]);
            row[VEL + j * 3..VEL + j * 3 + 3].copy_from_slice(&v.to_array());
        }
    }
}

/// Both persons' features as InterGen builds them: person 1 in its own frame, person 2
/// moved into person 1's frame. Returns `(person1, person2, rel)`.
pub fn two_person_features(
    p1: (&[Pose], &[[f32; 126]]),
    p2: (&[Pose], &[[f32; 126]]),
) -> (Vec<f32>, Vec<f32>, [f32; 3]) {
    let a = process_person(p1.0, p1.1);
    let b = process_person(p2.0, p2.1);
    let rel = relative_angle_xz(&a, &b);
    let mut f2 = b.features;
    move_into_frame(&mut f2, rel);
    (a.features, f2, rel)
}

/// Left/right mirror of a `[T, 262]` block (InterGen's "swap" augmentation): x of
/// positions and velocities negated, left/right joints exchanged, 6D components 1, 2, 4
/// negated and exchanged likewise, left/right contacts exchanged.
pub fn mirror_features(features: &[f32]) -> Vec<f32> {
    let mut out = features.to_vec();
    for (src, dst) in features.chunks_exact(D).zip(out.chunks_exact_mut(D)) {
        for j in 0..J {
            let m = mirror_joint(j);
            for base in [0, VEL] {
                dst[base + m * 3] = -src[base + j * 3];
                dst[base + m * 3 + 1] = src[base + j * 3 + 1];
                dst[base + m * 3 + 2] = src[base + j * 3 + 2];
            }
            if j > 0 {
                for k in 0..6 {
                    let s = if matches!(k, 1 | 2 | 4) { -1.0 } else { 1.0 };
                    dst[ROT + (m - 1) * 6 + k] = s * src[ROT + (j - 1) * 6 + k];
                }
            }
        }
        dst[CONTACT..CONTACT + 2].copy_from_slice(&src[CONTACT + 2..CONTACT + 4]);
        dst[CONTACT + 2..CONTACT + 4].copy_from_slice(&src[CONTACT..CONTACT + 2]);
    }
    out
}

/// Left/right mirror of positions (x negated, joints exchanged).
pub fn mirror_positions(positions: &[Pose]) -> Vec<Pose> {
    positions
        .iter()
        .map(|p| {
            let mut o = *p;
            for j in 0..J {
                let v = p[j];
                o[mirror_joint(j)] = Vec3::new(-v.x, v.y, v.z);
            }
            o
        })
        .collect()
}

/// Swaps "left" and "right" in a caption (word pieces too, as InterGen does, but without
/// its clockwise/counterclockwise chain bug).
pub fn mirror_caption(text: &str) -> String {
    text.replace("left", "\u{1}")
        .replace("right", "left")
        .replace('\u{1}', "right")
        .replace("counterclockwise", "\u{2}")
        .replace("clockwise", "counterclockwise")
        .replace('\u{2}', "clockwise")
}
