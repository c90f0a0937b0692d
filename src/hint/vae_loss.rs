//! The motion VAE's loss, Eq. 9 plus DART's temporal consistency ("delta") terms
//! adapted to the 262-d features (METHOD-NOTES §1.3):
//!
//! `L = w_rec · L_rec + β · L_KL + w_cons · L_cons + w_bone · L_bone`
//!
//! - `L_rec`: Huber (δ = 1, mean over elements) between the predicted and the
//!   ground-truth future, both in normalised feature space (DART's choice; Eq. 9 leaves
//!   the norm open). `w_rec = 1`.
//! - `L_KL`: KL(N(μ, σ²) ‖ N(0, I)), mean over elements; `β = 1e-4` (Table B-3).
//! - `L_cons`: on the K + 1 frames `[last history frame ; K predicted frames]`,
//!   de-normalised, the stored velocity channels of frame t must equal the position
//!   difference `p[t+1] − p[t]` for t = 0..K (so the first term ties the last history
//!   frame's velocity to the first predicted position: the seam). Measured in metres
//!   per frame as ½·mean squared error (Huber δ = 1 in its quadratic regime, which is
//!   where per-frame displacements live), `w_cons = 100` (DART's delta-loss weight).
//!   For a JMLS window every person's block is checked.
//! - `L_bone`: InterGen's bone-length loss (METHOD-NOTES §3.5, "BL"): on the de-normalised
//!   positions, the mean squared difference between the predicted and the ground-truth
//!   lengths of the 21 bones (parent → child, [`bones`]) in every predicted frame, metres².
//!   `w_bone = 10` (InterGen's weight). Eq. 9 has no such term; without it the decoded
//!   bones drift by a few centimetres within one window, and the autoregressive rollout
//!   compounds that window over window (measured in issue 7: 14–43 % per-bone spread over
//!   300 frames). Gradient scale: per metre of error this term pulls about 5× as hard as
//!   the normalised reconstruction does on one position channel.

// Joint indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::autograd::{concat, Var};
use crate::hint::canonical::{H, K};
use crate::hint::features::{D, VEL};
use crate::hint::skeleton::{bones, J};
use crate::nn::checkpoint::NormStats;
use crate::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// Loss weights (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// Reconstruction weight.
    pub rec: f32,
    /// β of the KL term.
    pub kl: f32,
    /// Weight of the velocity/position consistency term.
    pub consistency: f32,
    /// Weight of the bone-length term (0 in checkpoints written before it existed).
    #[serde(default)]
    pub bone: f32,
}

impl Default for LossWeights {
    fn default() -> LossWeights {
        LossWeights {
            rec: 1.0,
            kl: 1e-4,
            consistency: 100.0,
            bone: 10.0,
        }
    }
}

/// The total loss (for backward) and its parts (for logging).
pub struct VaeLoss {
    /// Weighted sum, a rank-0 Var.
    pub total: Var,
    /// L_rec.
    pub rec: f32,
    /// L_KL.
    pub kl: f32,
    /// L_cons.
    pub consistency: f32,
    /// L_bone.
    pub bone: f32,
}

/// Eq. 9 + consistency + bone lengths for `pred`, `target` `[B, K, W]` and `history` `[B, H, W]`
/// (normalised), `mu`/`logvar` `[B, d_z]`; `stats` are the W-wide normalisation.
pub fn vae_loss(
    pred: &Var,
    target: &Var,
    history: &Var,
    mu: &Var,
    logvar: &Var,
    stats: &NormStats,
    w: LossWeights,
) -> VaeLoss {
    let rec = pred.huber(target, 1.0);
    let kl = mu.kl_standard_normal(logvar);
    let cons = consistency_loss(pred, history, stats);
    let mut total = rec
        .mul_scalar(w.rec)
        .add(&kl.mul_scalar(w.kl))
        .add(&cons.mul_scalar(w.consistency));
    let mut bone = 0.0;
    if w.bone != 0.0 {
        let b = bone_length_loss(pred, target, stats);
        bone = b.value().item();
        total = total.add(&b.mul_scalar(w.bone));
    }
    VaeLoss {
        rec: rec.value().item(),
        kl: kl.value().item(),
        consistency: cons.value().item(),
        bone,
        total,
    }
}

/// `L_cons` (module docs) of normalised `pred` `[B, K, W]` after `history` `[B, H, W]`.
pub fn consistency_loss(pred: &Var, history: &Var, stats: &NormStats) -> Var {
    let s = pred.shape().to_vec();
    let width = s[2];
    assert!(
        s.len() == 3 && s[1] == K && width.is_multiple_of(D) && history.shape() == [s[0], H, width],
        "consistency_loss: pred {s:?} / history {:?} are not [B, {K}, W] / [B, {H}, W]",
        history.shape()
    );
    let (b, persons) = (s[0], width / D);
    let std = Var::constant(Tensor::from_slice(&stats.std, &[width]));
    let mean = Var::constant(Tensor::from_slice(&stats.mean, &[width]));
    let seq = concat(&[&history.narrow(1, H - 1, 1), pred], 1)
        .mul(&std)
        .add(&mean)
        .reshape(&[b, K + 1, persons, D]);
    let pos = seq.narrow(3, 0, VEL);
    let vel = seq.narrow(3, VEL, VEL).narrow(1, 0, K);
    let diff = pos.narrow(1, 1, K).sub(&pos.narrow(1, 0, K));
    vel.sub(&diff).square().mean().mul_scalar(0.5)
}

/// Bone lengths `[B, T, P, 21]` (metres) of normalised frames `x` `[B, T, W]`, W = P · D.
pub fn bone_lengths(x: &Var, stats: &NormStats) -> Var {
    let s = x.shape().to_vec();
    assert!(
        s.len() == 3 && s[2].is_multiple_of(D) && stats.std.len() == s[2],
        "bone_lengths: frames {s:?} are not [B, T, P·{D}] for stats of width {}",
        stats.std.len()
    );
    let (b, t, persons) = (s[0], s[1], s[2] / D);
    let std = Var::constant(Tensor::from_slice(&stats.std, &[s[2]]));
    let mean = Var::constant(Tensor::from_slice(&stats.mean, &[s[2]]));
    let pos = x
        .mul(&std)
        .add(&mean)
        .reshape(&[b, t, persons, D])
        .narrow(3, 0, 3 * J)
        .reshape(&[b, t, persons, J, 3]);
    let (parents, children): (Vec<usize>, Vec<usize>) = bones().into_iter().unzip();
    let d = pos
        .index_select(3, &children)
        .sub(&pos.index_select(3, &parents));
    // The 1e-10 keeps the square root's gradient finite on a zero-length bone.
    d.square().sum_axis(4, false).add_scalar(1e-10).sqrt()
}

/// `L_bone` (module docs) of normalised `pred` against `target`, both `[B, K, W]`.
pub fn bone_length_loss(pred: &Var, target: &Var, stats: &NormStats) -> Var {
    assert_eq!(
        pred.shape(),
        target.shape(),
        "bone_length_loss: pred {:?} vs target {:?}",
        pred.shape(),
        target.shape()
    );
    bone_lengths(pred, stats)
        .sub(&bone_lengths(target, stats))
        .square()
        .mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::canonical::person_window;
    use crate::hint::skeleton::{Pose, J};
    use glam::Vec3;

    /// Statistics that make normalisation a visible affine map.
    fn test_stats() -> NormStats {
        NormStats {
            mean: vec![0.1; D],
            std: vec![2.0; D],
        }
    }

    fn normalised(stats: &NormStats, x: &[f32]) -> Vec<f32> {
        let mut v = x.to_vec();
        crate::hint::vae::normalize_rows(stats, &mut v);
        v
    }

    #[test]
    fn consistent_features_cost_nothing_and_a_broken_seam_costs() {
        let poses: Vec<Pose> = (0..30)
            .map(|t| {
                let mut p = [Vec3::ZERO; J];
                for j in 0..J {
                    p[j] = Vec3::new(
                        0.1 * j as f32 - 1.0,
                        0.05 * j as f32,
                        0.03 * t as f32 + 0.01 * (t as f32 * 0.3 + j as f32).sin(),
                    );
                }
                p
            })
            .collect();
        let w = person_window(&poses, &[], 2);
        let stats = test_stats();
        let norm = |x: &[f32]| normalised(&stats, x);
        let h = Var::constant(Tensor::from_vec(norm(w.history()), &[1, H, D]));
        let f = Var::constant(Tensor::from_vec(norm(w.future()), &[1, K, D]));
        let c = consistency_loss(&f, &h, &stats).value().item();
        assert!(c < 1e-10, "consistent window costs {c}");
        // Move the first predicted frame's pelvis by 0.1 m: the seam term and the
        // first future velocity each see a 0.1 m error in one channel.
        let mut fut = w.future().to_vec();
        fut[0] += 0.1;
        let f = Var::constant(Tensor::from_vec(norm(&fut), &[1, K, D]));
        let c = consistency_loss(&f, &h, &stats).value().item();
        let expect = 0.5 * 2.0 * 0.01 / (K * VEL) as f32;
        assert!((c - expect).abs() < 1e-3 * expect, "{c} vs {expect}");
    }

    #[test]
    fn bone_loss_is_zero_on_the_truth_and_sees_a_stretched_bone() {
        let poses: Vec<Pose> = (0..30)
            .map(|t| {
                let mut p = crate::hint::generate::rest_pose();
                for q in p.iter_mut() {
                    *q += Vec3::new(0.02 * t as f32, 0.0, 0.0);
                }
                p
            })
            .collect();
        let w = person_window(&poses, &[], 2);
        let stats = test_stats();
        let norm = |x: &[f32]| normalised(&stats, x);
        let f = Var::constant(Tensor::from_vec(norm(w.future()), &[1, K, D]));
        let lengths = bone_lengths(&f, &stats).value();
        let expect = crate::hint::skeleton::bone_lengths(&poses[0]);
        for (k, l) in lengths.data().iter().enumerate() {
            assert!((l - expect[k % (J - 1)]).abs() < 1e-5, "bone {k}: {l}");
        }
        assert!(bone_length_loss(&f, &f, &stats).value().item() < 1e-12);
        // Move the head (joint 15, a leaf) 0.1 m further from the neck (12) in one
        // frame: only that bone changes, by 0.1 m, in 1 of the K · 21 lengths.
        let mut fut = w.future().to_vec();
        let row = &mut fut[3 * D..4 * D];
        let dir = (Vec3::from_slice(&row[45..48]) - Vec3::from_slice(&row[36..39])).normalize();
        for c in 0..3 {
            row[45 + c] += 0.1 * dir[c];
        }
        let g = Var::constant(Tensor::from_vec(norm(&fut), &[1, K, D]));
        let l = bone_length_loss(&g, &f, &stats).value().item();
        let expect = 0.01 / (K * (J - 1)) as f32;
        assert!((l - expect).abs() < 2e-3 * expect, "{l} vs {expect}");
    }
}
