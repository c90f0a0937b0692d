//! The 22-joint SMPL body layout shared by HumanML3D, InterGen/InterHuman and DART
//! (METHOD-NOTES §5), and the multi-person scene that every data path produces.
//!
//! Conventions used throughout `hint::`: positions are in metres, Y is up, the floor is
//! `y = 0`, and a person "faces +Z" when `up × (right_hip − left_hip)` points along +Z.
//! A scene holds N ≥ 2 persons with the same number of frames at one frame rate.

// Joint and feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use glam::Vec3;

/// Number of body joints in the SMPL layout.
pub const J: usize = 22;

/// Joint names, index = joint id.
pub const JOINT_NAMES: [&str; J] = [
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
];

/// Parent of each joint (`-1` for the pelvis). Parents always precede their children.
pub const PARENTS: [i32; J] = [
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
];

/// Unit rest-offset direction of each joint from its parent (Y-up, facing +Z, SMPL's
/// left side on +X): the HumanML3D raw offsets. Used for the written BVH's rest pose.
pub const REST_DIRECTIONS: [[f32; 3]; J] = [
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, 1.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
];

/// The five kinematic chains (right leg, left leg, spine, right arm, left arm); together
/// they name the 21 bones InterGen's bone-length loss uses.
pub const KINEMATIC_CHAINS: [&[usize]; 5] = [
    &[0, 2, 5, 8, 11],
    &[0, 1, 4, 7, 10],
    &[0, 3, 6, 9, 12, 15],
    &[9, 14, 17, 19, 21],
    &[9, 13, 16, 18, 20],
];

/// Facing joints: (right hip, left hip, right shoulder, left shoulder).
pub const FACE_JOINTS: [usize; 4] = [2, 1, 17, 16];
/// Left foot joints (ankle, foot) used for contacts.
pub const LEFT_FOOT: [usize; 2] = [7, 10];
/// Right foot joints (ankle, foot) used for contacts.
pub const RIGHT_FOOT: [usize; 2] = [8, 11];
/// Right-side joints, paired index by index with [`LEFT_JOINTS`].
pub const RIGHT_JOINTS: [usize; 8] = [2, 5, 8, 11, 14, 17, 19, 21];
/// Left-side joints, paired index by index with [`RIGHT_JOINTS`].
pub const LEFT_JOINTS: [usize; 8] = [1, 4, 7, 10, 13, 16, 18, 20];

/// The 21 bones as (parent, child) pairs, in joint order of the child.
pub fn bones() -> Vec<(usize, usize)> {
    (1..J).map(|c| (PARENTS[c] as usize, c)).collect()
}

/// The joint that a left/right mirror maps `j` onto (itself on the mid-line).
pub fn mirror_joint(j: usize) -> usize {
    if let Some(i) = RIGHT_JOINTS.iter().position(|&r| r == j) {
        return LEFT_JOINTS[i];
    }
    if let Some(i) = LEFT_JOINTS.iter().position(|&l| l == j) {
        return RIGHT_JOINTS[i];
    }
    j
}

/// Children of joint `j`, in index order.
pub fn children(j: usize) -> Vec<usize> {
    (0..J).filter(|&c| PARENTS[c] == j as i32).collect()
}

/// One frame of one person: the 22 joint positions.
pub type Pose = [Vec3; J];

/// One person's motion: joint positions per frame, plus optional parent-relative joint
/// rotations (6D per non-root joint, [`crate::hint::rotations`]) when the source has them.
#[derive(Clone, Debug, PartialEq)]
pub struct PersonMotion {
    /// `[T]` poses (metres, Y-up).
    pub positions: Vec<Pose>,
    /// `[T][21 * 6]` rotations in the InterGen 6D layout, or `None` to derive them on demand.
    pub rotations: Option<Vec<[f32; 126]>>,
}

impl PersonMotion {
    /// A motion from positions only.
    pub fn from_positions(positions: Vec<Pose>) -> PersonMotion {
        PersonMotion {
            positions,
            rotations: None,
        }
    }

    /// Number of frames T.
    pub fn frames(&self) -> usize {
        self.positions.len()
    }
}

/// A multi-person clip: N ≥ 2 persons with equal frame counts, a frame rate and captions.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// Identifier (file stem or clip id).
    pub id: String,
    /// Persons, in the dataset's order (person 1 first).
    pub persons: Vec<PersonMotion>,
    /// Frames per second.
    pub fps: f32,
    /// Captions describing the interaction (possibly empty).
    pub captions: Vec<String>,
}

impl Scene {
    /// Checks the invariants every consumer relies on: at least two persons, equal frame
    /// counts, at least one frame, finite values. `what` names the source in the message.
    pub fn validate(&self, what: &str) -> Result<(), String> {
        if self.persons.len() < 2 {
            return Err(format!(
                "{what}: a scene needs at least 2 persons, found {}",
                self.persons.len()
            ));
        }
        let t0 = self.persons[0].frames();
        for (i, p) in self.persons.iter().enumerate() {
            if p.frames() != t0 {
                return Err(format!(
                    "{what}: persons have different frame counts (person 1: {t0}, person {}: {})",
                    i + 1,
                    p.frames()
                ));
            }
            if let Some(r) = &p.rotations {
                if r.len() != p.frames() {
                    return Err(format!(
                        "{what}: person {} has {} rotation frames for {} position frames",
                        i + 1,
                        r.len(),
                        p.frames()
                    ));
                }
            }
            for (t, pose) in p.positions.iter().enumerate() {
                if pose.iter().any(|v| !v.is_finite()) {
                    return Err(format!(
                        "{what}: person {} frame {t} holds a NaN or infinite position",
                        i + 1
                    ));
                }
            }
        }
        if t0 == 0 {
            return Err(format!("{what}: the scene has no frames"));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(format!("{what}: frame rate {} is not positive", self.fps));
        }
        Ok(())
    }

    /// Number of frames T.
    pub fn frames(&self) -> usize {
        self.persons.first().map_or(0, |p| p.frames())
    }
}

/// Bone lengths of one pose, in [`bones`] order.
pub fn bone_lengths(pose: &Pose) -> [f32; J - 1] {
    let mut out = [0.0; J - 1];
    for c in 1..J {
        out[c - 1] = (pose[c] - pose[PARENTS[c] as usize]).length();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parents_precede_children_and_chains_cover_every_bone() {
        for c in 1..J {
            assert!((PARENTS[c] as usize) < c);
        }
        let mut seen = [false; J];
        for chain in KINEMATIC_CHAINS {
            for w in chain.windows(2) {
                assert_eq!(PARENTS[w[1]] as usize, w[0]);
                assert!(!seen[w[1]], "joint {} in two chains", w[1]);
                seen[w[1]] = true;
            }
        }
        assert_eq!(seen.iter().filter(|&&s| s).count(), 21);
    }

    #[test]
    fn mirror_is_an_involution_and_mirrors_rest_directions() {
        for j in 0..J {
            assert_eq!(mirror_joint(mirror_joint(j)), j);
            let m = mirror_joint(j);
            let (a, b) = (REST_DIRECTIONS[j], REST_DIRECTIONS[m]);
            assert_eq!([-a[0], a[1], a[2]], b, "joint {j}");
            assert!(
                JOINT_NAMES[j].replace("left", "right") == JOINT_NAMES[m]
                    || JOINT_NAMES[j].replace("right", "left") == JOINT_NAMES[m]
            );
        }
    }
}
