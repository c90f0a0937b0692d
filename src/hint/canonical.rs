//! The Canonicalized Latent Space inputs (paper §3.2): per person and per window of
//! H = 4 history + K = 16 future frames, the canonical transform (R_i, T_i) taken from
//! the window's **first history frame** (as DART does, METHOD-NOTES §2.5), the
//! canonicalised motion `M^c = R M + T` with its 262-d features recomputed in that frame,
//! the relative transform of Eq. 4 and the partners' histories in each person's frame
//! (Eq. 6).
//!
//! Canonical frame of a pose: yaw R turns the facing direction `up × (r_hip − l_hip)`
//! onto +Z, and T moves the pelvis to x = z = 0. Height is kept: each person's floor
//! stays at y = 0 (scenes are floored at load), which the foot-contact thresholds need.
//! So R is a rotation about Y and T is horizontal.

// Joint and feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::features::{facing, features_in_frame, qbetween, D, VEL};
use crate::hint::rotations::to_6d;
use crate::hint::skeleton::{Pose, Scene, J};
use glam::{Mat3, Quat, Vec3};

/// History frames per window.
pub const H: usize = 4;
/// Future frames per window.
pub const K: usize = 16;
/// Feature frames per window (H + K); a window reads H + K + 1 position frames because
/// velocities look one frame ahead.
pub const WINDOW: usize = H + K;

/// A rigid transform `x ↦ R x + T` (R a rotation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rigid {
    /// Rotation.
    pub r: Mat3,
    /// Translation.
    pub t: Vec3,
}

impl Rigid {
    /// The identity.
    pub const IDENTITY: Rigid = Rigid {
        r: Mat3::IDENTITY,
        t: Vec3::ZERO,
    };

    /// Canonical transform (R_i, T_i) of a pose: facing onto +Z, pelvis xz to the origin.
    pub fn canonical(pose: &Pose) -> Rigid {
        let f = facing(pose);
        let q = if f == Vec3::ZERO {
            Quat::IDENTITY
        } else {
            qbetween(f, Vec3::Z)
        };
        let r = Mat3::from_quat(q);
        let pelvis = Vec3::new(pose[0].x, 0.0, pose[0].z);
        Rigid {
            r,
            t: -(r * pelvis),
        }
    }

    /// Eq. 4: the transform from j's canonical frame to i's,
    /// `R^{i←j} = R_i R_jᵀ`, `T^{i←j} = T_i − R^{i←j} T_j`.
    pub fn relative(i: &Rigid, j: &Rigid) -> Rigid {
        let r = i.r * j.r.transpose();
        Rigid {
            r,
            t: i.t - r * j.t,
        }
    }

    /// Composition `self ∘ other` (apply `other` first).
    pub fn compose(&self, other: &Rigid) -> Rigid {
        Rigid {
            r: self.r * other.r,
            t: self.r * other.t + self.t,
        }
    }

    /// Inverse transform.
    pub fn inverse(&self) -> Rigid {
        let rt = self.r.transpose();
        Rigid {
            r: rt,
            t: -(rt * self.t),
        }
    }

    /// Applies to a point.
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.r * p + self.t
    }

    /// Applies to every joint of every pose.
    pub fn apply_poses(&self, poses: &[Pose]) -> Vec<Pose> {
        poses.iter().map(|p| p.map(|v| self.apply(v))).collect()
    }

    /// Applies to a `[T, 262]` feature block: positions move, velocities rotate,
    /// rotations (parent-relative) and contacts are unchanged.
    pub fn apply_features(&self, features: &mut [f32]) {
        for row in features.chunks_exact_mut(D) {
            for j in 0..J {
                let p = self.apply(Vec3::from_slice(&row[j * 3..j * 3 + 3]));
                row[j * 3..j * 3 + 3].copy_from_slice(&p.to_array());
                let v = self.r * Vec3::from_slice(&row[VEL + j * 3..VEL + j * 3 + 3]);
                row[VEL + j * 3..VEL + j * 3 + 3].copy_from_slice(&v.to_array());
            }
        }
    }

    /// The diffusion condition vector of a relative transform: the 6D of R (InterGen
    /// convention, [`to_6d`]) followed by T: 9 numbers.
    pub fn to_condition(&self) -> [f32; 9] {
        let s = to_6d(Quat::from_mat3(&self.r));
        [
            s[0], s[1], s[2], s[3], s[4], s[5], self.t.x, self.t.y, self.t.z,
        ]
    }

    /// Largest absolute difference between the matrices and translations of two transforms.
    pub fn max_diff(&self, other: &Rigid) -> f32 {
        let a = self.r.to_cols_array();
        let b = other.r.to_cols_array();
        let m = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        m.max((self.t - other.t).abs().max_element())
    }
}

/// One person's canonical window.
#[derive(Clone, Debug)]
pub struct PersonWindow {
    /// (R_i, T_i): world → this person's canonical frame.
    pub transform: Rigid,
    /// `[H + K + 1]` canonical poses.
    pub positions: Vec<Pose>,
    /// `[H + K, 262]` features recomputed in the canonical frame.
    pub features: Vec<f32>,
}

impl PersonWindow {
    /// The `[H, 262]` history block.
    pub fn history(&self) -> &[f32] {
        &self.features[..H * D]
    }
    /// The `[K, 262]` future block.
    pub fn future(&self) -> &[f32] {
        &self.features[H * D..]
    }
}

/// All persons' windows of one scene at one start frame, with the pairwise inputs.
#[derive(Clone, Debug)]
pub struct SceneWindow {
    /// First frame of the window (the first history frame) in the scene.
    pub start: usize,
    /// Per person.
    pub persons: Vec<PersonWindow>,
    /// `relative[i][j]` = (R^{i←j}, T^{i←j}) (Eq. 4).
    pub relative: Vec<Vec<Rigid>>,
    /// `partner_history[i][j]` = person j's `[H, 262]` history in i's frame (Eq. 6).
    pub partner_history: Vec<Vec<Vec<f32>>>,
}

/// Canonical window of one person starting at `start` (needs `start + H + K + 1` frames).
/// `rotations` holds one 126-block per frame (may be empty: zero rotation block).
pub fn person_window(positions: &[Pose], rotations: &[[f32; 126]], start: usize) -> PersonWindow {
    let frames = &positions[start..start + WINDOW + 1];
    let transform = Rigid::canonical(&frames[0]);
    let canon = transform.apply_poses(frames);
    let rots = if rotations.is_empty() {
        &[][..]
    } else {
        &rotations[start..start + WINDOW + 1]
    };
    PersonWindow {
        transform,
        features: features_in_frame(&canon, rots),
        positions: canon,
    }
}

/// Start frames of consecutive windows: 0, K, 2K, … so the history of window w + 1 is
/// the last H frames of window w.
pub fn window_starts(frames: usize) -> Vec<usize> {
    (0..)
        .map(|w| w * K)
        .take_while(|s| s + WINDOW < frames)
        .collect()
}

/// The window of every person of `scene` at `start`, with Eq. 4 and Eq. 6 for every
/// ordered pair. `rotations[i]` are person i's rotation blocks (may be empty).
pub fn scene_window(scene: &Scene, rotations: &[Vec<[f32; 126]>], start: usize) -> SceneWindow {
    let n = scene.persons.len();
    let persons: Vec<PersonWindow> = (0..n)
        .map(|i| {
            let r = rotations.get(i).map_or(&[][..], |v| v.as_slice());
            person_window(&scene.persons[i].positions, r, start)
        })
        .collect();
    let relative: Vec<Vec<Rigid>> = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| Rigid::relative(&persons[i].transform, &persons[j].transform))
                .collect()
        })
        .collect();
    let partner_history = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    let mut h = persons[j].history().to_vec();
                    relative[i][j].apply_features(&mut h);
                    h
                })
                .collect()
        })
        .collect();
    SceneWindow {
        start,
        persons,
        relative,
        partner_history,
    }
}
