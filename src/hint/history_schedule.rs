//! The three-phase history schedule of App. B.2 (DART's scheduled sampling,
//! METHOD-NOTES §1.4), shared by the VAE and the diffusion stage.
//!
//! - Phase I (ground-truth history): steps `0 .. stage1`.
//! - Phase II (mixed history): over the next `stage2` steps the probability of
//!   replacing a window's ground-truth history by the model's own prediction rises
//!   linearly from 0 to 1: `p(step) = (step − stage1) / stage2`.
//! - Phase III (predicted history): `p = 1` from `stage1 + stage2` on.
//!
//! A predicted history is built by [`next_history`]: the last H frames of
//! `[history ; predicted future]` (de-normalised), re-canonicalised at their first frame
//! (DART's predicted-joints mode, METHOD-NOTES §2.5: positions move into the new frame,
//! velocities rotate, rotations and contacts are kept). The ground-truth future of the
//! next window is unchanged.

// Joint indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::canonical::{Rigid, H, K};
use crate::hint::features::D;
use crate::hint::skeleton::{Pose, J};
use crate::tensor::SeededRng;
use glam::Vec3;
use serde::{Deserialize, Serialize};

/// Which phase a step belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Phase I: ground-truth history only.
    GroundTruth,
    /// Phase II: predicted history with linearly rising probability.
    Mixed,
    /// Phase III: predicted history only.
    Predicted,
}

/// Step counts of the three phases.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct HistorySchedule {
    /// Steps of phase I.
    pub stage1: u64,
    /// Steps of phase II (the ramp).
    pub stage2: u64,
    /// Steps of phase III.
    pub stage3: u64,
}

impl HistorySchedule {
    /// DART's VAE proportions (100k / 50k / 50k of 200k, METHOD-NOTES §1.4) scaled to
    /// `total` steps: ½, ¼, and the rest.
    pub fn dart_vae(total: u64) -> HistorySchedule {
        let stage1 = total / 2;
        let stage2 = total / 4;
        HistorySchedule {
            stage1,
            stage2,
            stage3: total - stage1 - stage2,
        }
    }

    /// The paper's proportions (Table B-3: 100k / 100k / 100k) scaled to `total`: thirds.
    pub fn thirds(total: u64) -> HistorySchedule {
        let stage1 = total / 3;
        let stage2 = total / 3;
        HistorySchedule {
            stage1,
            stage2,
            stage3: total - stage1 - stage2,
        }
    }

    /// All phases together.
    pub fn total(&self) -> u64 {
        self.stage1 + self.stage2 + self.stage3
    }

    /// The phase of the step taken after `step` completed steps.
    pub fn phase(&self, step: u64) -> Phase {
        if step < self.stage1 {
            Phase::GroundTruth
        } else if step < self.stage1 + self.stage2 {
            Phase::Mixed
        } else {
            Phase::Predicted
        }
    }

    /// Probability that the step after `step` completed steps uses a predicted history.
    pub fn predicted_probability(&self, step: u64) -> f32 {
        match self.phase(step) {
            Phase::GroundTruth => 0.0,
            Phase::Mixed => (step - self.stage1) as f32 / self.stage2 as f32,
            Phase::Predicted => 1.0,
        }
    }

    /// Draws, for each of `n` windows, whether it takes the predicted history. Phases I
    /// and III draw nothing from `rng` (the decision is certain).
    pub fn draw(&self, step: u64, n: usize, rng: &mut SeededRng) -> Vec<bool> {
        match self.phase(step) {
            Phase::GroundTruth => vec![false; n],
            Phase::Predicted => vec![true; n],
            Phase::Mixed => {
                let p = self.predicted_probability(step);
                (0..n).map(|_| rng.uniform() < p).collect()
            }
        }
    }
}

/// The history of the next window from this window's history `[H, W]` and predicted
/// future `[K, W]`, both de-normalised in the current window's frame, W = 262·P with P
/// persons per row (`[person 1 | person 2 | …]`, all in one frame).
///
/// Returns `(rel, history)`: `rel` maps the current frame to the new canonical frame
/// (taken from person 1's first kept pose, as [`Rigid::canonical`]), and `history` is
/// `[H, W]` in that new frame. Compose the world transform as `rel.compose(&old)`.
pub fn next_history(history: &[f32], future: &[f32], width: usize) -> (Rigid, Vec<f32>) {
    assert!(
        width.is_multiple_of(D) && history.len() == H * width && future.len() == K * width,
        "next_history: history {} and future {} values are not [{H}, {width}] and [{K}, {width}]",
        history.len(),
        future.len()
    );
    // H <= K, so the last H frames of [history ; future] all come from the future.
    let mut kept = future[(K - H) * width..].to_vec();
    let mut pose: Pose = [Vec3::ZERO; J];
    for j in 0..J {
        pose[j] = Vec3::from_slice(&kept[j * 3..j * 3 + 3]);
    }
    let rel = Rigid::canonical(&pose);
    for row in kept.chunks_exact_mut(width) {
        for block in row.chunks_exact_mut(D) {
            rel.apply_features(block);
        }
    }
    (rel, kept)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::canonical::person_window;
    use glam::Quat;

    #[test]
    fn probability_ramps_linearly_between_the_phases() {
        let s = HistorySchedule::dart_vae(400);
        assert_eq!((s.stage1, s.stage2, s.stage3), (200, 100, 100));
        assert_eq!(s.predicted_probability(0), 0.0);
        assert_eq!(s.predicted_probability(199), 0.0);
        assert_eq!(s.predicted_probability(200), 0.0);
        assert!((s.predicted_probability(250) - 0.5).abs() < 1e-6);
        assert!((s.predicted_probability(275) - 0.75).abs() < 1e-6);
        assert_eq!(s.predicted_probability(300), 1.0);
        assert_eq!(s.predicted_probability(10_000), 1.0);
        assert_eq!(s.phase(150), Phase::GroundTruth);
        assert_eq!(s.phase(299), Phase::Mixed);
        assert_eq!(s.phase(300), Phase::Predicted);
        // The empirical rate of predicted histories follows the ramp.
        let mut rng = SeededRng::new(3);
        let hits = s.draw(230, 20_000, &mut rng).iter().filter(|&&b| b).count();
        assert!((hits as f32 / 20_000.0 - 0.3).abs() < 0.015, "{hits}");
        assert!(s.draw(100, 5, &mut rng).iter().all(|b| !b));
        assert!(s.draw(350, 5, &mut rng).iter().all(|&b| b));
    }

    /// Feeding the ground-truth future must give exactly the ground truth's own next
    /// canonical history: the re-canonicalisation matches the data pipeline's.
    #[test]
    fn ground_truth_future_gives_the_next_windows_history() {
        let poses: Vec<Pose> = (0..60)
            .map(|t| {
                let s = t as f32 * 0.05;
                let q = Quat::from_rotation_y(0.7 * s);
                let mut p = [Vec3::ZERO; J];
                for j in 0..J {
                    let base = Vec3::new(
                        0.1 * (j as f32 - 10.0),
                        0.05 * j as f32 + 0.3 * (s + j as f32).sin().abs(),
                        0.02 * ((j * 7) % 5) as f32,
                    );
                    p[j] = q * base + Vec3::new(s, 0.0, 0.3 * s * s);
                }
                // Hips differ in x so a facing exists.
                p[1].x = -0.1;
                p[2].x = 0.1;
                p[1] = q * p[1];
                p[2] = q * p[2];
                p
            })
            .collect();
        let w0 = person_window(&poses, &[], 3);
        let w1 = person_window(&poses, &[], 3 + K);
        let (rel, h) = next_history(w0.history(), w0.future(), D);
        let expect = w1.transform.compose(&w0.transform.inverse());
        assert!(rel.max_diff(&expect) < 1e-4, "{rel:?} vs {expect:?}");
        for (a, b) in h.iter().zip(w1.history()) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }
}
