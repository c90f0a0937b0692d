//! Joint rotations for position-only sources (BVH after retargeting, generated joints):
//! one fixed definition, used both for the 6D rotation block of the 262-d features and
//! for the 22-joint BVH writer.
//!
//! Definition (position-based IK to a per-clip rest skeleton):
//! * The rest skeleton gives every joint an offset from its parent. For the two joints
//!   with several children (pelvis 0 → hips 1, 2 and spine1 3; spine3 9 → neck 12 and
//!   collars 13, 14) the children's offsets are measured in the joint's own frame on the
//!   reference frame (frame 0), so the rigid arrangement of the data is kept exactly.
//!   Every other offset is the HumanML3D rest direction (METHOD-NOTES §5, with the head
//!   pointing up) times the bone length on the reference frame.
//! * Global rotation of a multi-child joint: the orthonormal frame with x along
//!   left child − right child, z = x × (up child − joint), y = z × x.
//! * Global rotation of a single-child joint: its parent's global rotation times the
//!   minimal (swing-only) rotation carrying the child's rest offset onto the observed
//!   bone expressed in the parent's frame. Leaves (feet, head, wrists) keep their
//!   parent's rotation (local identity).
//! * Stored: the local rotation `R_j = G_parent⁻¹ G_j` of the 21 non-root joints, as
//!   InterGen's 6D (first two columns of R, row-major: R00, R01, R10, R11, R20, R21),
//!   at index j − 1. The root's global rotation is not stored (InterGen drops it).
//!
//! With these offsets, forward kinematics reproduces the input positions exactly
//! whenever bone lengths are constant (rigid source skeletons); the definition is
//! left/right mirror-equivariant, so InterGen's 6D mirror rule applies.

// Joint and feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::skeleton::{children, Pose, J, PARENTS, REST_DIRECTIONS};
use glam::{Mat3, Quat, Vec3};

/// Rest directions used by the IK: the HumanML3D table with the head pointing up.
fn rest_direction(j: usize) -> Vec3 {
    if j == 15 {
        return Vec3::Y;
    }
    Vec3::from(REST_DIRECTIONS[j])
}

/// Per-joint rest offsets from the parent, in the parent's frame.
#[derive(Clone, Debug, PartialEq)]
pub struct RestSkeleton {
    /// `offsets[j]`: offset of joint j from its parent (zero for the pelvis).
    pub offsets: [Vec3; J],
}

/// Joints whose rotation is fixed by three children: (joint, left, right, up).
const TRIADS: [(usize, usize, usize, usize); 2] = [(0, 1, 2, 3), (9, 13, 14, 12)];

fn triad_frame(pose: &Pose, j: usize) -> Option<Mat3> {
    let &(_, l, r, u) = TRIADS.iter().find(|t| t.0 == j)?;
    let x = (pose[l] - pose[r]).normalize_or_zero();
    let z = x.cross(pose[u] - pose[j]).normalize_or_zero();
    if x == Vec3::ZERO || z == Vec3::ZERO {
        return Some(Mat3::IDENTITY);
    }
    Some(Mat3::from_cols(x, z.cross(x), z))
}

/// Minimal rotation taking direction `a` onto direction `b` (identity if either is ~0).
pub fn between(a: Vec3, b: Vec3) -> Quat {
    let (a, b) = (a.normalize_or_zero(), b.normalize_or_zero());
    if a == Vec3::ZERO || b == Vec3::ZERO {
        return Quat::IDENTITY;
    }
    Quat::from_rotation_arc(a, b)
}

impl RestSkeleton {
    /// The rest skeleton of a clip, measured on `reference` (normally frame 0).
    pub fn from_pose(reference: &Pose) -> RestSkeleton {
        let mut offsets = [Vec3::ZERO; J];
        for c in 1..J {
            let p = PARENTS[c] as usize;
            offsets[c] = match triad_frame(reference, p) {
                Some(g) => g.transpose() * (reference[c] - reference[p]),
                None => rest_direction(c) * (reference[c] - reference[p]).length(),
            };
        }
        RestSkeleton { offsets }
    }

    /// Solves the local rotations of `pose`: returns the root position and, per joint,
    /// the rotation written in a BVH (`[0]` = root global, others parent-relative).
    pub fn solve(&self, pose: &Pose) -> (Vec3, [Quat; J]) {
        let (root, local, _) = self.solve_global(pose);
        (root, local)
    }

    /// Like [`RestSkeleton::solve`], also returning the global rotations.
    pub fn solve_global(&self, pose: &Pose) -> (Vec3, [Quat; J], [Quat; J]) {
        let mut global = [Quat::IDENTITY; J];
        let mut local = [Quat::IDENTITY; J];
        for j in 0..J {
            let parent_g = if j == 0 {
                Quat::IDENTITY
            } else {
                global[PARENTS[j] as usize]
            };
            let g = if let Some(m) = triad_frame(pose, j) {
                Quat::from_mat3(&m).normalize()
            } else {
                match children(j).as_slice() {
                    [c] => {
                        let seen = parent_g.inverse() * (pose[*c] - pose[j]);
                        parent_g * between(self.offsets[*c], seen)
                    }
                    _ => parent_g,
                }
            };
            global[j] = g.normalize();
            local[j] = (parent_g.inverse() * global[j]).normalize();
        }
        (pose[0], local, global)
    }

    /// Joints whose offset from their parent is fixed by the triad frames rather than by
    /// a swing: the hips and spine1 (under the pelvis) and the neck and collars (under
    /// spine3). When the source's hips or collars are not rigid in those frames (CMU's
    /// LHipJoint and LeftShoulder rotate), these offsets drift; [`RestSkeleton::residuals`]
    /// gives the drift so a BVH writer can carry it in position channels.
    pub fn is_triad_child(j: usize) -> bool {
        j > 0 && TRIADS.iter().any(|t| t.0 == PARENTS[j] as usize)
    }

    /// Per joint: observed offset from the parent, in the parent's global frame, minus
    /// the rest offset (nonzero only for [`RestSkeleton::is_triad_child`] joints of a
    /// non-rigid source). `global` comes from [`RestSkeleton::solve_global`].
    pub fn residuals(&self, pose: &Pose, global: &[Quat; J]) -> [Vec3; J] {
        let mut out = [Vec3::ZERO; J];
        for j in 1..J {
            if Self::is_triad_child(j) {
                let p = PARENTS[j] as usize;
                out[j] = global[p].inverse() * (pose[j] - pose[p]) - self.offsets[j];
            }
        }
        out
    }

    /// Forward kinematics: positions from the root position and BVH-style rotations.
    pub fn fk(&self, root: Vec3, local: &[Quat; J]) -> Pose {
        let mut pos = [Vec3::ZERO; J];
        let mut global = [Quat::IDENTITY; J];
        pos[0] = root;
        global[0] = local[0];
        for j in 1..J {
            let p = PARENTS[j] as usize;
            pos[j] = pos[p] + global[p] * self.offsets[j];
            global[j] = global[p] * local[j];
        }
        pos
    }
}

/// InterGen 6D of a rotation: the first two columns of its matrix, row by row.
pub fn to_6d(q: Quat) -> [f32; 6] {
    let m = Mat3::from_quat(q);
    let (c0, c1) = (m.x_axis, m.y_axis);
    [c0.x, c1.x, c0.y, c1.y, c0.z, c1.z]
}

/// Rotation from an InterGen 6D vector (Gram–Schmidt on the two columns).
pub fn from_6d(v: &[f32]) -> Quat {
    let a = Vec3::new(v[0], v[2], v[4]).normalize_or_zero();
    let b0 = Vec3::new(v[1], v[3], v[5]);
    let b = (b0 - a * a.dot(b0)).normalize_or_zero();
    if a == Vec3::ZERO || b == Vec3::ZERO {
        return Quat::IDENTITY;
    }
    Quat::from_mat3(&Mat3::from_cols(a, b, a.cross(b))).normalize()
}

/// The 126-wide rotation block (21 joints × 6D, joint j at index j − 1) of one pose.
pub fn rotations_6d(rest: &RestSkeleton, pose: &Pose) -> [f32; 126] {
    let (_, local) = rest.solve(pose);
    let mut out = [0.0; 126];
    for j in 1..J {
        out[(j - 1) * 6..j * 6].copy_from_slice(&to_6d(local[j]));
    }
    out
}

/// Rotation blocks for a whole motion, with the rest skeleton measured on frame 0.
pub fn motion_rotations_6d(positions: &[Pose]) -> Vec<[f32; 126]> {
    let Some(first) = positions.first() else {
        return Vec::new();
    };
    let rest = RestSkeleton::from_pose(first);
    positions.iter().map(|p| rotations_6d(&rest, p)).collect()
}

/// Positions from a root position, a root rotation and the 126-wide 6D block.
pub fn fk_from_6d(rest: &RestSkeleton, root: Vec3, root_rot: Quat, block: &[f32]) -> Pose {
    let mut local = [Quat::IDENTITY; J];
    local[0] = root_rot;
    for j in 1..J {
        local[j] = from_6d(&block[(j - 1) * 6..j * 6]);
    }
    rest.fk(root, &local)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wobbly_pose(t: f32) -> Pose {
        // A rigid rest skeleton posed by arbitrary local rotations gives a valid pose.
        let mut base = [Vec3::ZERO; J];
        for j in 1..J {
            base[j] = base[PARENTS[j] as usize]
                + Vec3::from(REST_DIRECTIONS[j]) * 0.1 * (1.0 + j as f32 * 0.05)
                + Vec3::new(0.0, 0.01 * j as f32, 0.02);
        }
        let rest = RestSkeleton::from_pose(&base);
        let mut local = [Quat::IDENTITY; J];
        for (j, l) in local.iter_mut().enumerate() {
            *l = Quat::from_euler(
                glam::EulerRot::ZXY,
                0.3 * (t + j as f32).sin(),
                0.5 * (t * 0.7 + j as f32).cos(),
                0.2 * t,
            );
        }
        rest.fk(Vec3::new(0.1, 0.9, -0.2), &local)
    }

    #[test]
    fn six_d_round_trips() {
        let q = Quat::from_euler(glam::EulerRot::ZXY, 0.4, -1.1, 2.0);
        assert!(from_6d(&to_6d(q)).dot(q).abs() > 1.0 - 1e-6);
    }

    #[test]
    fn positions_to_rotations_to_fk_round_trip() {
        let poses: Vec<Pose> = (0..5).map(|t| wobbly_pose(t as f32)).collect();
        let rest = RestSkeleton::from_pose(&poses[0]);
        for p in &poses {
            let (root, local) = rest.solve(p);
            let back = rest.fk(root, &local);
            for j in 0..J {
                assert!(
                    (back[j] - p[j]).length() < 2e-6,
                    "joint {j}: {:?} vs {:?}",
                    back[j],
                    p[j]
                );
            }
            let block = rotations_6d(&rest, p);
            let back6 = fk_from_6d(&rest, root, local[0], &block);
            for j in 0..J {
                assert!((back6[j] - p[j]).length() < 1e-5);
            }
        }
    }
}
