//! N-person autoregressive generation (paper §3.1, §3.5, B.4; DART's rollout,
//! METHOD-NOTES §2.4): the streaming [`Generator`].
//!
//! Each window, for every person i at once (one batch of N rows):
//! 1. conditions: i's normalised history in its own frame; every partner j's history
//!    moved into i's frame with (R^{i←j}, T^{i←j}) (Eq. 4, 6); the current text segment's
//!    word tokens and command token; the window's index inside the segment and the
//!    segment's T_N;
//! 2. the sampler runs S reverse steps from noise (classifier-free guidance batches the
//!    conditional and text-free rows in one pass), x̂₀ · latent std → the frozen decoder →
//!    K normalised future frames;
//! 3. world output: the future positions through i's inverse canonical transform;
//! 4. next history: the last H frames of `[history ; future]` re-canonicalised at their
//!    first frame ([`next_history`]), the world transform composed.
//!
//! A new text can be set at any window boundary ([`Generator::set_text`]): its window
//! index restarts at 0 with its own T_N (the paper's continuously updated guidance).
//!
//! **Bone-length projection** (a post-process beside the paper, on by default,
//! [`Generator::set_bone_projection`]): the 262-d features hold free joint positions, so
//! nothing in the paper's representation or losses ties a decoded window to one skeleton,
//! and because each window's history is the previous window's output the length errors
//! compound window over window (per-bone length std up to 20–48 % of the bone's median over
//! a 300-frame rollout of an early model, as `hint stats` measures it). After step 2, each
//! person's K decoded frames are rebuilt in kinematic order (parents before children,
//! [`PARENTS`]): every bone keeps its decoded direction and gets that person's length
//! measured on its first history frame ([`crate::hint::bone_projection`]). The velocity
//! channels are then recomputed from the corrected positions, so the next history (step 4)
//! is self-consistent; rotations (6D) and contacts stay as decoded. The world output is the
//! corrected motion. Each rebuilt frame hangs from the decoded pelvis horizontally and
//! keeps its decoded lowest-joint height (ground contact), so that systematically short or
//! long decoded legs do not push the feet through the floor or lift them off it.
//!
//! **Seam blending** (a post-process beside the paper, on by default,
//! [`Generator::set_seam_blend`]): before the projection, each window's first frames are
//! moved so that the first one continues the history (its last frame plus that frame's
//! velocity), the offset fading out over 8 frames ([`crate::hint::seam`] says why: the
//! window seams, not the motion inside the windows, carry the rollouts' jerk).

use crate::autograd::{no_grad, Var};
use crate::hint::bone_projection::{parent_bone_lengths, project_bone_lengths};
use crate::hint::canonical::{Rigid, H, K};
use crate::hint::conditions::{PersonConditions, TextCondition, WindowConditions};
use crate::hint::denoiser::Denoiser;
use crate::hint::diffusion::Diffusion;
use crate::hint::features::{features_in_frame, D};
use crate::hint::history_schedule::next_history;
use crate::hint::rotations::motion_rotations_6d;
use crate::hint::seam::blend_seam;
use crate::hint::skeleton::{Pose, J, PARENTS, REST_DIRECTIONS};
use crate::nn::module::Ctx;
use crate::tensor::SeededRng;
use glam::{Mat3, Vec3};
use std::sync::Arc;

mod sampling;
pub use sampling::{sample_latents, SampleOptions, SIDE_BY_SIDE_BYTES};

/// What the generator needs of the frozen Stage I model (implemented by the motion VAE).
/// Layouts: `z` `[B, d_z]` (unscaled), `history` `[B, H, D]` and `future` `[B, K, D]`
/// normalised, each person in its own canonical frame.
pub trait MotionCodec {
    /// d_z.
    fn latent_dim(&self) -> usize;
    /// The scale the denoiser's latents are divided by.
    fn latent_std(&self) -> f32;
    /// `(μ, log σ²)` of the future given the history.
    fn encode(&self, ctx: &Ctx, history: &Var, future: &Var) -> (Var, Var);
    /// The normalised future from a latent and the history.
    fn decode(&self, ctx: &Ctx, z: &Var, history: &Var) -> Var;
    /// Per-channel `(mean, std)` of the D-wide frames.
    fn stats(&self) -> (&[f32], &[f32]);
    /// Rest bone lengths of the model's training data: per joint, the length (metres) of
    /// the bone from its parent, index 0 = 0; `None` when the model does not know them
    /// ([`rest_histories_for`] then uses [`REST_BONES`]).
    fn rest_bones(&self) -> Option<[f32; J]> {
        None
    }
}

/// Normalises `[T, D]` rows in place.
pub fn normalize(codec: &dyn MotionCodec, x: &mut [f32]) {
    let (m, s) = codec.stats();
    for row in x.chunks_exact_mut(D) {
        for c in 0..D {
            row[c] = (row[c] - m[c]) / s[c];
        }
    }
}

/// De-normalises `[T, D]` rows in place.
pub fn denormalize(codec: &dyn MotionCodec, x: &mut [f32]) {
    let (m, s) = codec.stats();
    for row in x.chunks_exact_mut(D) {
        for c in 0..D {
            row[c] = row[c] * s[c] + m[c];
        }
    }
}

/// One partner row of the interaction condition (Eq. 4 and Eq. 6): partner j's
/// de-normalised history `[H, D]` moved into person i's canonical frame, normalised,
/// with the relative transform `R^{i←j}, T^{i←j}` as its 9-number condition.
pub fn partner_condition(
    codec: &dyn MotionCodec,
    me: &Rigid,
    partner: &Rigid,
    partner_history_denorm: &[f32],
) -> (Vec<f32>, [f32; 9]) {
    let rel = Rigid::relative(me, partner);
    let mut h = partner_history_denorm.to_vec();
    rel.apply_features(&mut h);
    normalize(codec, &mut h);
    (h, rel.to_condition())
}

/// One person's rolling state.
#[derive(Clone, Debug)]
struct PersonState {
    /// `[H, D]` normalised history in the person's current canonical frame.
    history: Vec<f32>,
    /// World → the current canonical frame.
    transform: Rigid,
    /// Per joint, the bone length from its parent on the first history frame (index 0 = 0).
    bones: [f32; J],
}

/// One generated window: K world-space frames per person.
#[derive(Clone, Debug)]
pub struct GeneratedWindow {
    /// `poses[i]` = person i's K frames.
    pub poses: Vec<Vec<Pose>>,
    /// Index of the window inside its text segment.
    pub seq_index: usize,
    /// Which text segment (0-based, counting [`Generator::set_text`] calls).
    pub segment: usize,
}

/// The streaming generator (module docs).
pub struct Generator<'a> {
    denoiser: &'a Denoiser,
    codec: &'a dyn MotionCodec,
    diffusion: Diffusion,
    opts: SampleOptions,
    persons: Vec<PersonState>,
    initial: Vec<Vec<Pose>>,
    text: Arc<TextCondition>,
    total_frames: usize,
    seq_index: usize,
    segment: usize,
    rng: SeededRng,
    project_bones: bool,
    seam_blend: bool,
}

impl<'a> Generator<'a> {
    /// Starts from each person's `H + 1` world-space history poses (the extra frame gives
    /// the last history frame its velocity), a first text and its T_N.
    pub fn new(
        denoiser: &'a Denoiser,
        codec: &'a dyn MotionCodec,
        history: &[Vec<Pose>],
        text: Arc<TextCondition>,
        total_frames: usize,
        opts: SampleOptions,
        seed: u64,
    ) -> Result<Generator<'a>, String> {
        if history.len() < 2 || history.len() > denoiser.config.max_partners + 1 {
            return Err(format!(
                "{} persons: this model handles 2 to {}",
                history.len(),
                denoiser.config.max_partners + 1
            ));
        }
        let persons = history
            .iter()
            .enumerate()
            .map(|(i, poses)| {
                if poses.len() < H + 1 {
                    return Err(format!(
                        "person {}: the history needs {} frames, got {}",
                        i + 1,
                        H + 1,
                        poses.len()
                    ));
                }
                let poses = &poses[poses.len() - (H + 1)..];
                let transform = Rigid::canonical(&poses[0]);
                let canon = transform.apply_poses(poses);
                let mut f = features_in_frame(&canon, &motion_rotations_6d(&canon));
                normalize(codec, &mut f);
                Ok(PersonState {
                    history: f,
                    transform,
                    bones: parent_bone_lengths(&poses[0]),
                })
            })
            .collect::<Result<Vec<_>, String>>()?;
        Ok(Generator {
            denoiser,
            codec,
            diffusion: Diffusion::cosine(denoiser.config.diffusion_steps),
            opts,
            persons,
            initial: history
                .iter()
                .map(|p| p[p.len() - H - 1..p.len() - 1].to_vec())
                .collect(),
            text,
            total_frames,
            seq_index: 0,
            segment: 0,
            rng: SeededRng::new(seed),
            project_bones: true,
            seam_blend: true,
        })
    }

    /// Turns the seam blending ([`crate::hint::seam`]) on (the default) or off.
    pub fn set_seam_blend(&mut self, on: bool) {
        self.seam_blend = on;
    }

    /// Turns the bone-length projection (module docs) on (the default) or off.
    pub fn set_bone_projection(&mut self, on: bool) {
        self.project_bones = on;
    }

    /// The H history frames each person starts from (world space), for output.
    pub fn initial_frames(&self) -> &[Vec<Pose>] {
        &self.initial
    }

    /// Number of persons N.
    pub fn persons(&self) -> usize {
        self.persons.len()
    }

    /// Switches to a new text segment at this window boundary, with its own T_N.
    pub fn set_text(&mut self, text: Arc<TextCondition>, total_frames: usize) {
        self.text = text;
        self.total_frames = total_frames;
        self.seq_index = 0;
        self.segment += 1;
    }

    /// The condition rows of the current window (one per person).
    pub fn conditions(&self) -> Vec<PersonConditions> {
        let n = self.persons.len();
        let denorm: Vec<Vec<f32>> = self
            .persons
            .iter()
            .map(|p| {
                let mut h = p.history.clone();
                denormalize(self.codec, &mut h);
                h
            })
            .collect();
        (0..n)
            .map(|i| {
                let partners = (0..n)
                    .filter(|&j| j != i)
                    .map(|j| {
                        partner_condition(
                            self.codec,
                            &self.persons[i].transform,
                            &self.persons[j].transform,
                            &denorm[j],
                        )
                    })
                    .collect();
                PersonConditions {
                    history: self.persons[i].history.clone(),
                    partners,
                    text: self.text.clone(),
                    text_dropped: false,
                    seq_index: self.seq_index,
                    total_frames: self.total_frames,
                }
            })
            .collect()
    }

    /// Generates the next K frames of every person.
    pub fn next_window(&mut self) -> GeneratedWindow {
        let n = self.persons.len();
        let conds =
            WindowConditions::build(&self.conditions(), self.denoiser.config.max_partners, None);
        let z = sample_latents(
            self.denoiser,
            &self.diffusion,
            &conds,
            self.opts,
            self.codec.latent_std(),
            &mut self.rng,
        );
        let future = no_grad(|| {
            self.codec
                .decode(
                    &Ctx::eval(),
                    &Var::constant(z),
                    &Var::constant(conds.history.clone()),
                )
                .value()
                .data()
                .to_vec()
        });
        let mut poses = Vec::with_capacity(n);
        for (i, p) in self.persons.iter_mut().enumerate() {
            let mut hist = p.history.clone();
            denormalize(self.codec, &mut hist);
            let mut fut = future[i * K * D..(i + 1) * K * D].to_vec();
            denormalize(self.codec, &mut fut);
            if self.seam_blend {
                blend_seam(&hist, &mut fut);
            }
            if self.project_bones {
                project_bone_lengths(&mut fut, &p.bones);
            }
            let back = p.transform.inverse();
            poses.push(
                fut.chunks_exact(D)
                    .map(|row| {
                        let mut pose = [Vec3::ZERO; J];
                        for (j, q) in pose.iter_mut().enumerate() {
                            *q = back.apply(Vec3::from_slice(&row[j * 3..j * 3 + 3]));
                        }
                        pose
                    })
                    .collect(),
            );
            let (rel, mut next) = next_history(&hist, &fut, D);
            normalize(self.codec, &mut next);
            p.history = next;
            p.transform = rel.compose(&p.transform);
        }
        let out = GeneratedWindow {
            poses,
            seq_index: self.seq_index,
            segment: self.segment,
        };
        self.seq_index += 1;
        out
    }
}

/// Bone lengths (metres) from each joint's parent for the built-in standing rest pose
/// (index 0 = 0), used when the codec has no [`MotionCodec::rest_bones`].
pub const REST_BONES: [f32; J] = [
    0.0, 0.1, 0.1, 0.12, 0.38, 0.38, 0.14, 0.4, 0.4, 0.06, 0.12, 0.12, 0.2, 0.1, 0.1, 0.1, 0.13,
    0.13, 0.26, 0.26, 0.25, 0.25,
];

/// A standing rest pose facing +Z, feet on the floor, with the built-in [`REST_BONES`].
pub fn rest_pose() -> Pose {
    rest_pose_with_bones(&REST_BONES)
}

/// A standing rest pose facing +Z, feet on the floor, with the given bone lengths (per
/// joint, from its parent, metres; index 0 is ignored) along [`REST_DIRECTIONS`].
pub fn rest_pose_with_bones(bones: &[f32; J]) -> Pose {
    let mut p = [Vec3::ZERO; J];
    for j in 1..J {
        let d = Vec3::from_array(REST_DIRECTIONS[j]);
        p[j] = p[PARENTS[j] as usize] + d * bones[j];
    }
    let floor = p.iter().map(|v| v.y).fold(f32::INFINITY, f32::min);
    p.map(|v| v - Vec3::Y * floor)
}

/// `n` persons standing still for `H + 1` frames on a circle of radius `radius`, each
/// facing the centre (two persons face each other `2·radius` apart), with the built-in
/// [`REST_BONES`].
pub fn rest_histories(n: usize, radius: f32) -> Vec<Vec<Pose>> {
    rest_histories_with_bones(n, radius, &REST_BONES)
}

/// [`rest_histories`] for the codec's data: its [`MotionCodec::rest_bones`] when it has
/// them, else [`REST_BONES`]. Bone lengths that are not finite and non-negative are an
/// error (they come from a model file).
pub fn rest_histories_for(
    codec: &dyn MotionCodec,
    n: usize,
    radius: f32,
) -> Result<Vec<Vec<Pose>>, String> {
    let bones = match codec.rest_bones() {
        Some(b) => {
            if let Some(j) = (1..J).find(|&j| !(b[j].is_finite() && b[j] >= 0.0)) {
                return Err(format!(
                    "the model's rest bone length of joint {j} is {} (expected a finite length >= 0)",
                    b[j]
                ));
            }
            b
        }
        None => REST_BONES,
    };
    Ok(rest_histories_with_bones(n, radius, &bones))
}

/// [`rest_histories`] with the given bone lengths (per joint, from its parent, metres).
pub fn rest_histories_with_bones(n: usize, radius: f32, bones: &[f32; J]) -> Vec<Vec<Pose>> {
    let base = rest_pose_with_bones(bones);
    (0..n)
        .map(|i| {
            let a = std::f32::consts::TAU * i as f32 / n as f32;
            let pos = Vec3::new(radius * a.sin(), 0.0, radius * a.cos());
            // Face the centre: rotate +Z onto −pos.
            let yaw = (-pos.x).atan2(-pos.z);
            let r = Mat3::from_rotation_y(yaw);
            let pose = base.map(|v| r * v + pos);
            vec![pose; H + 1]
        })
        .collect()
}

/// A codec with normalisation statistics only, for unit tests of code that never encodes
/// or decodes (conditions, metrics).
#[cfg(test)]
pub(crate) struct StatsOnlyCodec(pub Vec<f32>, pub Vec<f32>);

#[cfg(test)]
impl MotionCodec for StatsOnlyCodec {
    fn latent_dim(&self) -> usize {
        1
    }
    fn latent_std(&self) -> f32 {
        1.0
    }
    fn encode(&self, _: &Ctx, _: &Var, _: &Var) -> (Var, Var) {
        unreachable!("a stats-only codec does not encode")
    }
    fn decode(&self, _: &Ctx, _: &Var, _: &Var) -> Var {
        unreachable!("a stats-only codec does not decode")
    }
    fn stats(&self) -> (&[f32], &[f32]) {
        (&self.0, &self.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::features::facing;

    #[test]
    fn rest_histories_face_the_centre() {
        for n in [2, 3, 4] {
            let h = rest_histories(n, 0.8);
            assert_eq!(h.len(), n);
            for p in &h {
                assert_eq!(p.len(), H + 1);
                let f = facing(&p[0]);
                let to_centre = Vec3::new(-p[0][0].x, 0.0, -p[0][0].z).normalize();
                assert!(f.normalize().dot(to_centre) > 0.99, "{f:?} {to_centre:?}");
                let low = p[0].iter().map(|v| v.y).fold(f32::INFINITY, f32::min);
                assert!(low.abs() < 1e-6);
            }
        }
    }

    #[test]
    fn rest_pose_takes_the_given_bone_lengths() {
        let mut bones = REST_BONES;
        bones[4] = 0.45;
        bones[18] = 0.3;
        let got = parent_bone_lengths(&rest_pose_with_bones(&bones));
        for j in 1..J {
            assert!((got[j] - bones[j]).abs() < 1e-6, "joint {j}");
        }
        assert_eq!(rest_pose(), rest_pose_with_bones(&REST_BONES));
    }
}
