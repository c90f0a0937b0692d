//! Writing 22-joint motions as BVH (re-imports through [`crate::hint::retarget::smpl_mapping`]
//! and opens in Blender). Rotations come from the IK of [`crate::hint::rotations`]; the rest
//! skeleton is measured on frame 0. The six joints placed by the pelvis and spine3 frames
//! (hips, spine1, neck, collars) also carry position channels holding their drift from the
//! rest offset (zero for rigid sources such as SMPL or the Daz salsa skeleton; up to a few
//! centimetres for CMU, whose hip and collar joints rotate), so the written file reproduces
//! every joint position to the 6 decimals of the text format.

use crate::hint::io::bvh::{format_bvh, WriteFrame, WriteJoint};
use crate::hint::io::write_atomic;
use crate::hint::rotations::RestSkeleton;
use crate::hint::skeleton::{children, Pose, J, JOINT_NAMES, PARENTS};
use glam::Vec3;
use std::path::Path;

/// The BVH text of a 22-joint motion (metres, Y-up) at `fps`.
pub fn smpl_bvh_string(positions: &[Pose], fps: f32) -> String {
    let Some(first) = positions.first() else {
        return format_bvh(
            &joints(&RestSkeleton::from_pose(&[Vec3::ZERO; J])),
            &[],
            fps,
        );
    };
    let rest = RestSkeleton::from_pose(first);
    let frames: Vec<WriteFrame> = positions
        .iter()
        .map(|p| {
            let (root, local, global) = rest.solve_global(p);
            let mut trans = rest.residuals(p, &global).to_vec();
            trans[0] = root;
            (trans, local.to_vec())
        })
        .collect();
    format_bvh(&joints(&rest), &frames, fps)
}

fn joints(rest: &RestSkeleton) -> Vec<WriteJoint> {
    (0..J)
        .map(|j| WriteJoint {
            name: JOINT_NAMES[j].to_string(),
            parent: (j > 0).then(|| PARENTS[j] as usize),
            offset: rest.offsets[j],
            // Leaves get a short End Site along their bone so viewers draw them.
            translates: RestSkeleton::is_triad_child(j),
            end_site: children(j)
                .is_empty()
                .then(|| rest.offsets[j].normalize_or_zero() * 0.05),
        })
        .collect()
}

/// Writes a 22-joint motion to `path` (temporary file, then rename).
pub fn write_smpl_bvh(path: &Path, positions: &[Pose], fps: f32) -> Result<(), String> {
    write_atomic(path, smpl_bvh_string(positions, fps).as_bytes())
}
