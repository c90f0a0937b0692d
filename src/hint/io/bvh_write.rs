//! Writing 22-joint motions as BVH (re-imports through [`crate::hint::retarget::smpl_mapping`]
//! and opens in Blender). Rotations come from the IK of [`crate::hint::rotations`]; the rest
//! skeleton is measured on frame 0. The six joints placed by the pelvis and spine3 frames
//! (hips, spine1, neck, collars) also carry position channels holding their drift from the
//! rest offset (zero for rigid sources such as SMPL or the Daz salsa skeleton; up to a few
//! centimetres for CMU, whose hip and collar joints rotate), so the written file reproduces
//! every joint position to the 6 decimals of the text format.

use crate::hint::io::write_atomic;
use crate::hint::rotations::RestSkeleton;
use crate::hint::skeleton::{children, Pose, J, JOINT_NAMES, PARENTS};
use glam::{DQuat, EulerRot, Quat, Vec3};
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

/// A joint to write: name, parent, offset, channels (3 rotation channels, plus 3 position
/// channels on the root) and an optional End Site.
#[derive(Clone, Debug)]
pub struct WriteJoint {
    /// Joint name.
    pub name: String,
    /// Parent index (`None` for the root, which must come first).
    pub parent: Option<usize>,
    /// Rest offset from the parent.
    pub offset: Vec3,
    /// End Site offset for a leaf joint.
    pub end_site: Option<Vec3>,
    /// Whether the joint carries position channels (always true for the root).
    pub translates: bool,
}

/// One frame to write: per joint a translation (used where the joint translates; the
/// root's is its world position, others' are added to their OFFSET) and a local rotation.
pub type WriteFrame = (Vec<Vec3>, Vec<Quat>);

/// Formats a BVH with channels `Xposition Yposition Zposition Zrotation Xrotation
/// Yrotation` on translating joints (the root at least) and `Zrotation Xrotation
/// Yrotation` on every other joint.
pub fn format_bvh(joints: &[WriteJoint], frames: &[WriteFrame], fps: f32) -> String {
    use std::fmt::Write;
    let mut s = String::from("HIERARCHY\n");
    // Depth-first order by explicit stack so nesting matches the parent links.
    fn emit(s: &mut String, joints: &[WriteJoint], j: usize, depth: usize) {
        let ind = "\t".repeat(depth);
        let jt = &joints[j];
        let kw = if jt.parent.is_none() { "ROOT" } else { "JOINT" };
        let _ = writeln!(s, "{ind}{kw} {}\n{ind}{{", jt.name);
        let o = jt.offset;
        let _ = writeln!(s, "{ind}\tOFFSET {:.6} {:.6} {:.6}", o.x, o.y, o.z);
        if jt.translates || jt.parent.is_none() {
            let _ = writeln!(
                s,
                "{ind}\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
            );
        } else {
            let _ = writeln!(s, "{ind}\tCHANNELS 3 Zrotation Xrotation Yrotation");
        }
        for c in (0..joints.len()).filter(|&c| joints[c].parent == Some(j)) {
            emit(s, joints, c, depth + 1);
        }
        if let Some(e) = jt.end_site {
            let _ = writeln!(
                s,
                "{ind}\tEnd Site\n{ind}\t{{\n{ind}\t\tOFFSET {:.6} {:.6} {:.6}\n{ind}\t}}",
                e.x, e.y, e.z
            );
        }
        let _ = writeln!(s, "{ind}}}");
    }
    emit(&mut s, joints, 0, 0);
    let _ = writeln!(
        s,
        "MOTION\nFrames: {}\nFrame Time: {:.8}",
        frames.len(),
        1.0 / fps
    );
    // Children are emitted in index order under each parent, so the file's joint order
    // (which defines the column order) is the depth-first order computed here.
    let mut order = Vec::new();
    let mut stack = vec![0usize];
    while let Some(j) = stack.pop() {
        order.push(j);
        let kids: Vec<usize> = (0..joints.len())
            .filter(|&c| joints[c].parent == Some(j))
            .collect();
        stack.extend(kids.into_iter().rev());
    }
    for (trans, rots) in frames {
        for (k, &j) in order.iter().enumerate() {
            let sep = if k == 0 { "" } else { " " };
            if joints[j].translates || joints[j].parent.is_none() {
                let t = trans[j];
                let _ = write!(s, "{sep}{:.6} {:.6} {:.6} ", t.x, t.y, t.z);
            } else {
                s.push_str(sep);
            }
            let (z, x, y) = euler_zxy_degrees(rots[j]);
            let _ = write!(s, "{z:.6} {x:.6} {y:.6}");
        }
        s.push('\n');
    }
    s
}

/// Euler angles (degrees) of `q` for the channel order `Zrotation Xrotation Yrotation`,
/// i.e. `q = Rz(z) · Rx(x) · Ry(y)`, computed in double precision.
pub fn euler_zxy_degrees(q: Quat) -> (f64, f64, f64) {
    let d = DQuat::from_xyzw(q.x as f64, q.y as f64, q.z as f64, q.w as f64).normalize();
    let (z, x, y) = d.to_euler(EulerRot::ZXY);
    (z.to_degrees(), x.to_degrees(), y.to_degrees())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_zxy_recomposes() {
        let q =
            Quat::from_rotation_z(0.3) * Quat::from_rotation_x(-1.2) * Quat::from_rotation_y(2.5);
        let (z, x, y) = euler_zxy_degrees(q);
        let r = Quat::from_rotation_z((z as f32).to_radians())
            * Quat::from_rotation_x((x as f32).to_radians())
            * Quat::from_rotation_y((y as f32).to_radians());
        assert!(r.dot(q).abs() > 1.0 - 1e-6, "{q:?} vs {r:?}");
    }
}
