//! Statistics of world-space pose sequences, for judging generated rollouts against
//! ground truth (issue 7's acceptance: root height, bone-length drift, foot sliding and
//! inter-person penetration). Every figure is computed from joint positions only
//! (`[T]` poses of 22 joints, Y-up metres, [`crate::hint::skeleton`]); the command line
//! is in [`crate::hint::motion_stats_cli`], the printed table in
//! [`crate::hint::motion_stats_table`] (re-exported here).
//!
//! Definitions (per person sequence, then pooled over sequences by [`StatsAccumulator`]):
//! - **Root height**: the pelvis's height above the floor, per frame; mean, min, max.
//! - **Root speed**: the pelvis's mean horizontal speed (m/s); with the pelvis distance
//!   below it tells walking from dancing in place, which is how text steering is read.
//! - **Bone-length drift**: for each of the 21 bones ([`crate::hint::skeleton::bones`]),
//!   the standard deviation of its length over the frames and the largest
//!   `|len(t) − len(0)|`, in metres and divided by the bone's median length over the
//!   sequence. Pooled: the max over every bone of every sequence, and the mean over
//!   bones and sequences (each sequence weighted by its frame count). A rigid skeleton gives 0; mocap solved through
//!   forward kinematics gives ~0; a decoder that does not constrain bones does not.
//! - **Foot sliding** ("foot skating" as DART and OmniControl measure it): the mean
//!   horizontal speed (m/s) of the ankle and foot joints ([`LEFT_FOOT`], [`RIGHT_FOOT`])
//!   over the frame steps `t → t + 1` on which that joint is in ground contact at both
//!   ends. Contact is height alone: within [`CONTACT_HEIGHT`] of the floor (0.12 m for
//!   the ankles, 0.05 m for the feet/toes) — the heights of InterGen's contact labels
//!   that the training features use, so "in contact" means what it means in the data.
//!   Their velocity criterion is left out on purpose: it would keep only the steps that
//!   do not slide and so define sliding away. The share of joint-steps in contact is
//!   reported beside the speed, because motion that floats above the floor has few
//!   contacts and a small speed for the wrong reason. These heights are generous (an
//!   ankle stays under 12 cm through part of the swing, and dancers pivot), so ground
//!   truth slides too (about 0.3 m/s on the CMU pairs): read the figure against the
//!   ground-truth column, not against 0.
//! - **Floor**: per frame, the depth of the lowest joint below the floor
//!   (`max(0, floor − min_j y_j)`), mean and max, and the mean height of the lowest
//!   joint above the floor (clearance; floating shows here). The floor is `y = 0` for
//!   generated motion (the rest pose and the training data stand on it). Ground truth
//!   as the loaders give it is floored at each person's lowest joint over the clip, the
//!   very convention the model learns, so its floor is `y = 0` too and its penetration
//!   is 0 by construction: compare generated penetration to 0 and clearances to each other.
//! - **Inter-person** (every pair of persons, every frame): the closest joint-to-joint
//!   distance (min over 22 × 22 joint pairs), the mean horizontal pelvis-to-pelvis
//!   distance, and the overlap depth of the skeletal
//!   sphere proxy of App. G ([`SPHERE_RADII`]): `max over joint pairs of
//!   max(0, r_a + r_b − ‖c_a − c_b‖)`. No joint pair is excluded, so bodies that touch on
//!   purpose (a high five, holding hands, a hand on a shoulder) legitimately overlap:
//!   two touching wrists' spheres already overlap by r_a + r_b = 8 cm, and the CMU
//!   ground truth reaches 13 cm. The ground-truth column says how much such contact
//!   the data holds. Reported: the
//!   minimum and mean closest distance, the mean and max depth, and the share of
//!   frames deeper than [`DEEP_OVERLAP`] (2 cm).
//! - **Jitter**: the mean joint jerk magnitude `‖p(t+3) − 3p(t+2) + 3p(t+1) − p(t)‖·fps³`
//!   (m/s³); high-frequency noise dominates it. For generated scenes whose `scene.json`
//!   records the window layout, it is also split into the stencils that cross a window
//!   seam and those inside one window: a rollout whose windows do not continue each other
//!   shows it in the first.

// Joint indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::features::CONTACT_HEIGHT;
use crate::hint::interaction_losses::SPHERE_RADII;
use crate::hint::skeleton::{bone_lengths, Pose, J, LEFT_FOOT, RIGHT_FOOT};
use serde::Serialize;

pub use crate::hint::motion_stats_table::{format_table, summary, table_rows};

/// Overlap depth (metres) above which a frame counts as deeply interpenetrating.
pub const DEEP_OVERLAP: f32 = 0.02;

/// Drift of one bone over one sequence.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoneDrift {
    /// Median length over the frames, metres.
    pub median: f32,
    /// Standard deviation of the length over the frames, metres.
    pub std: f32,
    /// Largest `|len(t) − len(0)|`, metres.
    pub max_dev0: f32,
}

/// Per-bone drift of one sequence, in [`crate::hint::skeleton::bones`] order (21 entries;
/// an empty sequence gives zeros).
pub fn bone_drift(poses: &[Pose]) -> Vec<BoneDrift> {
    let lens: Vec<[f32; J - 1]> = poses.iter().map(bone_lengths).collect();
    (0..J - 1)
        .map(|k| {
            let mut v: Vec<f32> = lens.iter().map(|l| l[k]).collect();
            if v.is_empty() {
                return BoneDrift {
                    median: 0.0,
                    std: 0.0,
                    max_dev0: 0.0,
                };
            }
            let first = v[0];
            let n = v.len() as f64;
            let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
            let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
            let max_dev0 = v.iter().map(|&x| (x - first).abs()).fold(0.0, f32::max);
            v.sort_by(|a, b| a.total_cmp(b));
            BoneDrift {
                median: v[v.len() / 2],
                std: var.sqrt() as f32,
                max_dev0,
            }
        })
        .collect()
}

/// Foot contact and sliding of one sequence.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FootSliding {
    /// Joint-steps examined (4 foot joints × (T − 1)).
    pub steps: usize,
    /// Joint-steps in contact at both ends.
    pub contact_steps: usize,
    /// Sum of the horizontal speeds (m/s) over the contact steps.
    pub speed_sum: f64,
}

/// Foot sliding of one sequence at `fps` above a floor at height `floor` (module docs).
pub fn foot_sliding(poses: &[Pose], fps: f32, floor: f32) -> FootSliding {
    let feet = [LEFT_FOOT[0], LEFT_FOOT[1], RIGHT_FOOT[0], RIGHT_FOOT[1]];
    let mut out = FootSliding::default();
    for w in poses.windows(2) {
        for (k, &j) in feet.iter().enumerate() {
            out.steps += 1;
            let limit = floor + CONTACT_HEIGHT[k % 2];
            if w[0][j].y < limit && w[1][j].y < limit {
                let d = w[1][j] - w[0][j];
                out.contact_steps += 1;
                out.speed_sum += (d.x.hypot(d.z) * fps) as f64;
            }
        }
    }
    out
}

/// `(closest joint-to-joint distance, sphere-proxy overlap depth)` of two poses, metres.
pub fn pair_overlap(a: &Pose, b: &Pose) -> (f32, f32) {
    let mut closest = f32::INFINITY;
    let mut depth = 0.0f32;
    for i in 0..J {
        for j in 0..J {
            let d = (a[i] - b[j]).length();
            closest = closest.min(d);
            depth = depth.max(SPHERE_RADII[i] + SPHERE_RADII[j] - d);
        }
    }
    (closest, depth)
}

/// Joint `j`'s jerk magnitude over the 4-frame stencil `w` (m/s³, `fps3` = fps³).
fn jerk(w: &[Pose], j: usize, fps3: f64) -> f64 {
    let d = w[3][j] - 3.0 * w[2][j] + 3.0 * w[1][j] - w[0][j];
    d.length() as f64 * fps3
}

/// Running sums over any number of person sequences and person pairs.
#[derive(Clone, Debug)]
pub struct StatsAccumulator {
    sequences: usize,
    frames: usize,
    root_sum: f64,
    root_min: f32,
    root_max: f32,
    root_speed_sum: f64,
    root_speed_n: usize,
    // [std m, std rel, dev0 m, dev0 rel]: max, frame-weighted sum of per-sequence means,
    // and the weight.
    bone_max: [f32; 4],
    bone_wsum: [f64; 4],
    bone_w: f64,
    foot: FootSliding,
    pen_sum: f64,
    pen_max: f32,
    clear_sum: f64,
    jerk_sum: f64,
    jerk_n: usize,
    // [across a seam, inside a window]: sums and counts.
    seam_jerk_sum: [f64; 2],
    seam_jerk_n: [usize; 2],
    pairs: usize,
    pair_frames: usize,
    closest_min: f32,
    closest_sum: f64,
    pelvis_sum: f64,
    depth_sum: f64,
    depth_max: f32,
    deep_frames: usize,
}

impl Default for StatsAccumulator {
    fn default() -> Self {
        StatsAccumulator {
            sequences: 0,
            frames: 0,
            root_sum: 0.0,
            root_min: f32::INFINITY,
            root_max: f32::NEG_INFINITY,
            root_speed_sum: 0.0,
            root_speed_n: 0,
            bone_max: [0.0; 4],
            bone_wsum: [0.0; 4],
            bone_w: 0.0,
            foot: FootSliding::default(),
            pen_sum: 0.0,
            pen_max: 0.0,
            clear_sum: 0.0,
            jerk_sum: 0.0,
            jerk_n: 0,
            seam_jerk_sum: [0.0; 2],
            seam_jerk_n: [0; 2],
            pairs: 0,
            pair_frames: 0,
            closest_min: f32::INFINITY,
            closest_sum: 0.0,
            pelvis_sum: 0.0,
            depth_sum: 0.0,
            depth_max: 0.0,
            deep_frames: 0,
        }
    }
}

impl StatsAccumulator {
    /// Adds one person's `[T]` poses at `fps` over a floor at height `floor`.
    pub fn add_person(&mut self, poses: &[Pose], fps: f32, floor: f32) {
        if poses.is_empty() {
            return;
        }
        self.sequences += 1;
        self.frames += poses.len();
        for p in poses {
            let h = p[0].y - floor;
            self.root_sum += h as f64;
            self.root_min = self.root_min.min(h);
            self.root_max = self.root_max.max(h);
            let low = p.iter().map(|v| v.y).fold(f32::INFINITY, f32::min) - floor;
            let pen = (-low).max(0.0);
            self.pen_sum += pen as f64;
            self.pen_max = self.pen_max.max(pen);
            self.clear_sum += low.max(0.0) as f64;
        }
        for w in poses.windows(2) {
            let d = w[1][0] - w[0][0];
            self.root_speed_sum += (d.x.hypot(d.z) * fps) as f64;
            self.root_speed_n += 1;
        }
        let drift = bone_drift(poses);
        let mut means = [0.0f64; 4];
        for d in &drift {
            let rel = |x: f32| if d.median > 1e-6 { x / d.median } else { 0.0 };
            let v = [d.std, rel(d.std), d.max_dev0, rel(d.max_dev0)];
            for k in 0..4 {
                self.bone_max[k] = self.bone_max[k].max(v[k]);
                means[k] += v[k] as f64 / drift.len() as f64;
            }
        }
        let w = poses.len() as f64;
        for k in 0..4 {
            self.bone_wsum[k] += means[k] * w;
        }
        self.bone_w += w;
        let f = foot_sliding(poses, fps, floor);
        self.foot.steps += f.steps;
        self.foot.contact_steps += f.contact_steps;
        self.foot.speed_sum += f.speed_sum;
        let fps3 = (fps as f64).powi(3);
        for w in poses.windows(4) {
            for j in 0..J {
                self.jerk_sum += jerk(w, j, fps3);
                self.jerk_n += 1;
            }
        }
    }

    /// Splits one generated person's jerk by window seams: `history` start frames, then
    /// windows of `window` frames, so seams lie between frames `b − 1` and `b` for
    /// `b = history + m · window`. A jerk stencil over frames `t..t + 3` crosses a seam
    /// when `b − 3 ≤ t ≤ b − 1` for some seam `b`.
    pub fn add_seams(&mut self, poses: &[Pose], fps: f32, history: usize, window: usize) {
        assert!(window > 0, "add_seams: window length 0");
        let fps3 = (fps as f64).powi(3);
        for (t, w) in poses.windows(4).enumerate() {
            // The first seam b ≥ t + 1; the stencil crosses it when b ≤ t + 3.
            let crosses = if t + 3 < history {
                false
            } else if t < history {
                true
            } else {
                let next = history + (t + 1 - history).div_ceil(window) * window;
                next <= t + 3
            };
            let slot = if crosses { 0 } else { 1 };
            for j in 0..J {
                self.seam_jerk_sum[slot] += jerk(w, j, fps3);
                self.seam_jerk_n[slot] += 1;
            }
        }
    }

    /// Adds one pair of persons (equal frame counts; extra frames of the longer are ignored).
    pub fn add_pair(&mut self, a: &[Pose], b: &[Pose]) {
        self.pairs += 1;
        for (pa, pb) in a.iter().zip(b) {
            let (closest, depth) = pair_overlap(pa, pb);
            self.pair_frames += 1;
            self.closest_min = self.closest_min.min(closest);
            self.closest_sum += closest as f64;
            let d = pa[0] - pb[0];
            self.pelvis_sum += d.x.hypot(d.z) as f64;
            let depth = depth.max(0.0);
            self.depth_sum += depth as f64;
            self.depth_max = self.depth_max.max(depth);
            if depth > DEEP_OVERLAP {
                self.deep_frames += 1;
            }
        }
    }

    /// Adds a scene: every person, and every pair of persons.
    pub fn add_scene(&mut self, persons: &[Vec<Pose>], fps: f32, floor: f32) {
        for p in persons {
            self.add_person(p, fps, floor);
        }
        for i in 0..persons.len() {
            for j in i + 1..persons.len() {
                self.add_pair(&persons[i], &persons[j]);
            }
        }
    }

    /// The pooled figures (`None` where nothing was measured).
    pub fn report(&self) -> StatsReport {
        let div = |s: f64, n: usize| (n > 0).then(|| (s / n as f64) as f32);
        let fin = |v: f32| v.is_finite().then_some(v);
        let bone = |k: usize| BoneFigure {
            max: self.bone_max[k],
            mean: if self.bone_w > 0.0 {
                (self.bone_wsum[k] / self.bone_w) as f32
            } else {
                0.0
            },
        };
        StatsReport {
            sequences: self.sequences,
            frames: self.frames,
            root_height_mean: div(self.root_sum, self.frames),
            root_height_min: fin(self.root_min),
            root_height_max: fin(self.root_max),
            root_speed_mean: div(self.root_speed_sum, self.root_speed_n),
            bone_std_m: bone(0),
            bone_std_rel: bone(1),
            bone_dev0_m: bone(2),
            bone_dev0_rel: bone(3),
            foot_contact_share: div(self.foot.contact_steps as f64, self.foot.steps),
            foot_contact_speed: div(self.foot.speed_sum, self.foot.contact_steps),
            floor_penetration_mean: div(self.pen_sum, self.frames),
            floor_penetration_max: (self.frames > 0).then_some(self.pen_max),
            floor_clearance_mean: div(self.clear_sum, self.frames),
            jerk_mean: div(self.jerk_sum, self.jerk_n),
            jerk_seam_mean: div(self.seam_jerk_sum[0], self.seam_jerk_n[0]),
            jerk_within_mean: div(self.seam_jerk_sum[1], self.seam_jerk_n[1]),
            pairs: self.pairs,
            pair_frames: self.pair_frames,
            closest_min: fin(self.closest_min),
            closest_mean: div(self.closest_sum, self.pair_frames),
            pelvis_distance_mean: div(self.pelvis_sum, self.pair_frames),
            overlap_mean: div(self.depth_sum, self.pair_frames),
            overlap_max: (self.pair_frames > 0).then_some(self.depth_max),
            overlap_deep_share: div(self.deep_frames as f64, self.pair_frames),
        }
    }
}

/// Max and mean of a per-bone figure.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BoneFigure {
    /// Max over every bone of every sequence.
    pub max: f32,
    /// Mean over bones and sequences (sequences weighted by frames).
    pub mean: f32,
}

/// Pooled statistics (module docs for the definitions; metres, m/s, shares in 0..1).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StatsReport {
    /// Person sequences measured.
    pub sequences: usize,
    /// Person-frames measured.
    pub frames: usize,
    /// Mean pelvis height above the floor.
    pub root_height_mean: Option<f32>,
    /// Lowest pelvis height.
    pub root_height_min: Option<f32>,
    /// Highest pelvis height.
    pub root_height_max: Option<f32>,
    /// Mean horizontal pelvis speed (m/s).
    pub root_speed_mean: Option<f32>,
    /// Per-bone length std over frames, metres.
    pub bone_std_m: BoneFigure,
    /// Per-bone length std relative to the bone's median length.
    pub bone_std_rel: BoneFigure,
    /// Per-bone max |len − len at frame 0|, metres.
    pub bone_dev0_m: BoneFigure,
    /// The same relative to the median length.
    pub bone_dev0_rel: BoneFigure,
    /// Share of foot joint-steps in ground contact.
    pub foot_contact_share: Option<f32>,
    /// Mean horizontal speed of foot joints in contact, m/s.
    pub foot_contact_speed: Option<f32>,
    /// Mean depth of the lowest joint below the floor.
    pub floor_penetration_mean: Option<f32>,
    /// Max depth below the floor.
    pub floor_penetration_max: Option<f32>,
    /// Mean height of the lowest joint above the floor.
    pub floor_clearance_mean: Option<f32>,
    /// Mean joint jerk magnitude, m/s³.
    pub jerk_mean: Option<f32>,
    /// Generated scenes only ([`StatsAccumulator::add_seams`]): mean jerk of the
    /// stencils that cross a window seam, m/s³.
    pub jerk_seam_mean: Option<f32>,
    /// Generated scenes only: mean jerk of the stencils inside one window, m/s³.
    pub jerk_within_mean: Option<f32>,
    /// Person pairs measured.
    pub pairs: usize,
    /// Pair-frames measured.
    pub pair_frames: usize,
    /// Closest joint-to-joint distance over every pair-frame.
    pub closest_min: Option<f32>,
    /// Mean per-frame closest distance.
    pub closest_mean: Option<f32>,
    /// Mean horizontal pelvis-to-pelvis distance of a pair (m).
    pub pelvis_distance_mean: Option<f32>,
    /// Mean per-frame sphere-proxy overlap depth.
    pub overlap_mean: Option<f32>,
    /// Max overlap depth.
    pub overlap_max: Option<f32>,
    /// Share of pair-frames deeper than [`DEEP_OVERLAP`].
    pub overlap_deep_share: Option<f32>,
}

/// Statistics of one scene (every person over a floor at `y = 0`, every pair).
pub fn scene_stats(persons: &[Vec<Pose>], fps: f32) -> StatsReport {
    let mut acc = StatsAccumulator::default();
    acc.add_scene(persons, fps, 0.0);
    acc.report()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::skeleton::bones;
    use glam::Vec3;

    fn standing(offset: Vec3) -> Pose {
        let mut p = crate::hint::generate::rest_pose();
        for v in p.iter_mut() {
            *v += offset;
        }
        p
    }

    #[test]
    fn single_frame_gives_zero_drift_and_no_speed() {
        let r = scene_stats(
            &[vec![standing(Vec3::ZERO)], vec![standing(Vec3::X * 3.0)]],
            30.0,
        );
        assert_eq!(r.frames, 2);
        assert_eq!(r.bone_std_m.max, 0.0);
        assert_eq!(r.foot_contact_speed, None);
        assert_eq!(r.jerk_mean, None);
        assert_eq!(r.overlap_max, Some(0.0));
        assert_eq!(bone_drift(&[standing(Vec3::ZERO)]).len(), bones().len());
    }
}
