//! The interaction regularisers of Stage II (paper Eq. 10, App. B.2 Eq. B-1..B-3,
//! InterGen's definitions in METHOD-NOTES §3.5) and the optional skeletal-SDF
//! penetration loss (App. G, Eq. G-4..G-7), on decoded joints of a pair of persons
//! expressed in one frame (the target person A's).
//!
//! ```text
//! D(a, b)[i, j] = ‖a_i − b_j‖                          (22 × 22 per frame)
//! L_aff  = mean_{mask} (D_gt − D_pred)²,  mask = D_gt   < D̄₁ = 0.1 m        (B-1)
//! L_dist = mean_{mask} (D_gt − D_pred)²,  mask = D_pred < D̄₂ = 1.0 m        (B-2)
//! L_ori  = mean ‖O_gt − O_pred‖²,  O = 6D of the yaw from A's facing to B's (B-3)
//! d_B(x) = min_j ‖x − c_j‖ − r_j                        spheres at B's joints (G-4)
//! L_pen(A→B) = mean_{p ∈ joints of A} max(0, −d_B(p))²                      (G-5)
//! L_pen = L_pen(A→B) + L_pen(B→A)                                            (G-6)
//! ```
//!
//! Truncation (App. B.2: "only applied at lower diffusion timesteps"): a row contributes
//! only when its diffusion step t ≤ `cutoff`; [`DEFAULT_CUTOFF_FRACTION`] puts the cut-off
//! at 70 % of the steps like InterGen's t ≤ 700 of 1000 (t ≤ 6 of 10 steps).
//! Layouts: joints `[B, K, J, 3]` (J = 22), rows B, per-row step `t [B]`.

use crate::autograd::Var;
use crate::hint::canonical::Rigid;
use crate::hint::skeleton::J;
use crate::tensor::{Tensor, Transpose};

/// D̄₁ of Eq. B-1 (Table B-3).
pub const AFFINITY_THRESHOLD: f32 = 0.1;
/// D̄₂ of Eq. B-2 (Table B-3).
pub const DISTANCE_THRESHOLD: f32 = 1.0;
/// Fraction of the diffusion steps (from t = 0) on which the regularisers apply.
pub const DEFAULT_CUTOFF_FRACTION: f32 = 0.7;

/// Sphere radii (metres) of the skeletal SDF proxy (App. G), one per SMPL joint: torso
/// joints get larger spheres than limb joints, hands and feet the smallest.
pub const SPHERE_RADII: [f32; J] = [
    0.12, 0.09, 0.09, 0.11, 0.07, 0.07, 0.11, 0.05, 0.05, 0.11, 0.04, 0.04, 0.07, 0.07, 0.07, 0.09,
    0.06, 0.06, 0.05, 0.05, 0.04, 0.04,
];

/// λ's of Eq. 10 and G-7 (Table B-3, App. G).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct InteractionWeights {
    /// λ_aff = 0.1.
    pub affinity: f32,
    /// λ_dist = 0.1.
    pub distance: f32,
    /// λ_ori = 1e-4.
    pub orientation: f32,
    /// λ_pen = 0.1 (used only when `penetration` is on).
    pub pen: f32,
    /// Whether L_pen (App. G) is added.
    pub penetration: bool,
}

impl Default for InteractionWeights {
    fn default() -> Self {
        InteractionWeights {
            affinity: 0.1,
            distance: 0.1,
            orientation: 1e-4,
            pen: 0.1,
            penetration: false,
        }
    }
}

/// The denormalised joint positions `[B, K, J, 3]` of normalised features `[B, K, W]`
/// (positions are the first 66 channels; `mean`/`std` are the W-wide statistics).
pub fn joint_positions(features: &Var, mean: &[f32], std: &[f32]) -> Var {
    let s = features.shape().to_vec();
    assert!(
        s.len() == 3 && s[2] >= 3 * J && mean.len() >= 3 * J && std.len() >= 3 * J,
        "joint_positions: features {s:?} are not [B, K, W >= 66]"
    );
    let sd = Var::constant(Tensor::from_slice(&std[..3 * J], &[3 * J]));
    let mu = Var::constant(Tensor::from_slice(&mean[..3 * J], &[3 * J]));
    features
        .narrow(2, 0, 3 * J)
        .mul(&sd)
        .add(&mu)
        .reshape(&[s[0], s[1], J, 3])
}

/// Moves joints `[B, K, J, 3]` by one rigid transform per row: `p ↦ R p + T`.
pub fn transform_joints(joints: &Var, transforms: &[Rigid]) -> Var {
    let s = joints.shape().to_vec();
    assert!(
        s.len() == 4 && s[0] == transforms.len() && s[3] == 3,
        "transform_joints: joints {s:?} with {} transforms",
        transforms.len()
    );
    let b = s[0];
    let mut r = Vec::with_capacity(b * 9);
    let mut t = Vec::with_capacity(b * 3);
    for x in transforms {
        // Row-major R so that p·Rᵀ (points as rows) is `matmul_t(R, N, T)`.
        r.extend_from_slice(&x.r.transpose().to_cols_array());
        t.extend_from_slice(&x.t.to_array());
    }
    let rm = Var::constant(Tensor::from_vec(r, &[b, 3, 3]));
    let tv = Var::constant(Tensor::from_vec(t, &[b, 1, 3]));
    joints
        .reshape(&[b, s[1] * J, 3])
        .matmul_t(&rm, Transpose::N, Transpose::T)
        .add(&tv)
        .reshape(&s)
}

/// Pairwise joint distances `[B, K, J, J]` between persons a and b, `[B, K, J, 3]` each.
pub fn distance_map(a: &Var, b: &Var) -> Var {
    let s = a.shape().to_vec();
    assert_eq!(a.shape(), b.shape(), "distance_map: shapes differ");
    let (bb, k) = (s[0], s[1]);
    let d = a
        .reshape(&[bb, k, J, 1, 3])
        .sub(&b.reshape(&[bb, k, 1, J, 3]));
    // The small floor keeps the square root differentiable at coincident joints.
    d.square().sum_axis(4, false).add_scalar(1e-8).sqrt()
}

/// Per-row mask `[B, 1, 1, 1]` of the rows whose step is within the cut-off.
fn row_mask(t: &[usize], cutoff: usize) -> Tensor {
    let m: Vec<f32> = t
        .iter()
        .map(|&s| if s <= cutoff { 1.0 } else { 0.0 })
        .collect();
    Tensor::from_vec(m, &[t.len(), 1, 1, 1])
}

/// `sum(mask · (a − b)²) / max(1, sum(mask))`.
fn masked_mse(a: &Var, b: &Var, mask: Tensor) -> Var {
    let count = mask.data().iter().sum::<f32>().max(1.0);
    a.sub(b)
        .square()
        .mul(&Var::constant(mask))
        .sum()
        .mul_scalar(1.0 / count)
}

/// Eq. B-1 and B-2: `(L_aff, L_dist)` from the predicted and ground-truth distance maps.
pub fn affinity_and_distance(pred: &Var, gt: &Var, t: &[usize], cutoff: usize) -> (Var, Var) {
    let rows = row_mask(t, cutoff);
    let mask_of = |d: &Tensor, thr: f32| {
        let m: Vec<f32> = d
            .data()
            .iter()
            .map(|&x| if x < thr { 1.0 } else { 0.0 })
            .collect();
        Tensor::from_vec(m, d.shape()).mul(&rows)
    };
    let aff = masked_mse(gt, pred, mask_of(&gt.value(), AFFINITY_THRESHOLD));
    let dist = masked_mse(gt, pred, mask_of(&pred.value(), DISTANCE_THRESHOLD));
    (aff, dist)
}

/// Facing direction `(f_x, f_z)` of each frame, `[B, K, 1]` each: up × (right hip − left
/// hip), normalised in the ground plane.
fn facing(j: &Var) -> (Var, Var) {
    let across = j.narrow(2, 2, 1).sub(&j.narrow(2, 1, 1)); // [B, K, 1, 3]
    let ax = across.narrow(3, 0, 1);
    let az = across.narrow(3, 2, 1);
    // up × a = (a_z, 0, −a_x).
    let norm = az.square().add(&ax.square()).add_scalar(1e-8).sqrt();
    (az.div(&norm), ax.neg().div(&norm))
}

/// The 6D `[B, K, 1, 6]` of the yaw taking A's facing onto B's (InterGen's relative
/// orientation, as a rotation about Y: columns (c, 0, −s) and (0, 1, 0)).
pub fn relative_orientation(a: &Var, b: &Var) -> Var {
    let (ax, az) = facing(a);
    let (bx, bz) = facing(b);
    let c = ax.mul(&bx).add(&az.mul(&bz));
    let s = az.mul(&bx).sub(&ax.mul(&bz));
    let zero = c.mul_scalar(0.0);
    let one = zero.add_scalar(1.0);
    crate::autograd::concat(&[&c, &zero, &s.neg(), &zero, &one, &zero], 3)
}

/// Eq. B-3 on the rows within the cut-off.
pub fn orientation_loss(pa: &Var, pb: &Var, ga: &Var, gb: &Var, t: &[usize], cutoff: usize) -> Var {
    let pred = relative_orientation(pa, pb);
    let gt = relative_orientation(ga, gb);
    let mut mask = row_mask(t, cutoff);
    let s = pred.shape().to_vec();
    mask = mask.mul(&Tensor::ones(&s));
    masked_mse(&pred, &gt, mask)
}

/// Eq. G-4..G-6 from the predicted distance map `D[i, j] = ‖a_i − b_j‖` `[B, K, J, J]`:
/// A's joints as query points against B's spheres (min over j) plus B's joints against
/// A's spheres (min over i). The min is taken on values and differentiated through the
/// selected sphere (the sub-gradient of the min).
pub fn penetration_loss(dmap: &Var, t: &[usize], cutoff: usize) -> Var {
    let s = dmap.shape().to_vec();
    let (b, k) = (s[0], s[1]);
    let d = dmap.value();
    let rows = row_mask(t, cutoff);
    let mut total: Option<Var> = None;
    for a_into_b in [true, false] {
        // sdf[i, j] = D[i, j] − r_(sphere owner).
        let mut radii = vec![0.0; J * J];
        for i in 0..J {
            for j in 0..J {
                radii[i * J + j] = if a_into_b {
                    SPHERE_RADII[j]
                } else {
                    SPHERE_RADII[i]
                };
            }
        }
        let sdf = dmap.sub(&Var::constant(Tensor::from_vec(radii.clone(), &[J, J])));
        let mut pick = vec![0.0; b * k * J * J];
        for f in 0..b * k {
            let m = &d.data()[f * J * J..(f + 1) * J * J];
            for p in 0..J {
                let at = |q: usize| if a_into_b { p * J + q } else { q * J + p };
                let best = (0..J)
                    .min_by(|&x, &y| {
                        (m[at(x)] - radii[at(x)]).total_cmp(&(m[at(y)] - radii[at(y)]))
                    })
                    .unwrap_or(0);
                pick[f * J * J + at(best)] = 1.0;
            }
        }
        let pick = Tensor::from_vec(pick, &s).mul(&rows);
        let count = (rows.data().iter().sum::<f32>() * (k * J) as f32).max(1.0);
        let term = sdf
            .neg()
            .relu()
            .square()
            .mul(&Var::constant(pick))
            .sum()
            .mul_scalar(1.0 / count);
        total = Some(match total {
            None => term,
            Some(x) => x.add(&term),
        });
    }
    total.unwrap_or_else(|| Var::constant(Tensor::scalar(0.0)))
}

/// Eq. 10's regulariser (plus G-7's when enabled) for pairs of rows: predicted and
/// ground-truth joints of A and B, all `[B, K, J, 3]` in A's frame.
pub fn interaction_loss(
    w: &InteractionWeights,
    pred: (&Var, &Var),
    gt: (&Var, &Var),
    t: &[usize],
    cutoff: usize,
) -> Var {
    let dp = distance_map(pred.0, pred.1);
    let dg = distance_map(gt.0, gt.1);
    let (aff, dist) = affinity_and_distance(&dp, &dg, t, cutoff);
    let ori = orientation_loss(pred.0, pred.1, gt.0, gt.1, t, cutoff);
    let mut loss = aff
        .mul_scalar(w.affinity)
        .add(&dist.mul_scalar(w.distance))
        .add(&ori.mul_scalar(w.orientation));
    if w.penetration {
        loss = loss.add(&penetration_loss(&dp, t, cutoff).mul_scalar(w.pen));
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::SeededRng;
    use glam::{Mat3, Vec3};

    fn person(offset: Vec3, yaw: f32, seed: u64) -> Var {
        let mut rng = SeededRng::new(seed);
        let r = Mat3::from_rotation_y(yaw);
        let mut v = Vec::new();
        for _ in 0..2 {
            for j in 0..J {
                let mut p = Vec3::new(
                    0.3 * rng.normal(),
                    0.5 + 0.4 * rng.uniform(),
                    0.1 * rng.normal(),
                );
                // Hips: left on +x, right on −x (SMPL's layout) so the facing is +Z.
                if j == 1 {
                    p = Vec3::new(0.1, 0.9, 0.0);
                }
                if j == 2 {
                    p = Vec3::new(-0.1, 0.9, 0.0);
                }
                v.extend_from_slice(&(r * p + offset).to_array());
            }
        }
        Var::param(Tensor::from_vec(v, &[1, 2, J, 3]))
    }

    #[test]
    fn losses_vanish_on_the_ground_truth_and_mask_by_step() {
        let a = person(Vec3::ZERO, 0.0, 1);
        let b = person(Vec3::new(0.0, 0.0, 0.5), 3.0, 2);
        let w = InteractionWeights {
            penetration: false,
            ..Default::default()
        };
        let same = interaction_loss(&w, (&a, &b), (&a, &b), &[0], 6);
        assert!(same.value().item().abs() < 1e-10);
        let b2 = person(Vec3::new(0.0, 0.0, 0.6), 2.5, 2);
        let diff = interaction_loss(&w, (&a, &b2), (&a, &b), &[0], 6);
        assert!(diff.value().item() > 1e-4);
        // Above the cut-off the row contributes nothing.
        let off = interaction_loss(&w, (&a, &b2), (&a, &b), &[8], 6);
        assert_eq!(off.value().item(), 0.0);
        // Gradients reach the prediction.
        let g = diff.backward();
        assert!(g.get(&b2).unwrap().data().iter().any(|x| x.abs() > 0.0));
    }

    #[test]
    fn orientation_is_the_relative_yaw() {
        let a = person(Vec3::ZERO, 0.0, 1);
        let b = person(Vec3::new(1.0, 0.0, 0.0), 0.9, 3);
        let o = relative_orientation(&a, &b).value();
        assert!(
            (o.data()[0] - 0.9f32.cos()).abs() < 1e-5,
            "{:?}",
            &o.data()[..6]
        );
        assert!(
            (o.data()[2] + 0.9f32.sin()).abs() < 1e-5 || (o.data()[2] - 0.9f32.sin()).abs() < 1e-5
        );
    }

    #[test]
    fn penetration_is_zero_apart_and_positive_when_overlapping() {
        let a = person(Vec3::ZERO, 0.0, 1);
        let far = person(Vec3::new(3.0, 0.0, 0.0), 0.0, 2);
        let near = person(Vec3::new(0.05, 0.0, 0.0), 0.0, 2);
        assert_eq!(
            penetration_loss(&distance_map(&a, &far), &[0], 6)
                .value()
                .item(),
            0.0
        );
        let p = penetration_loss(&distance_map(&a, &near), &[0], 6);
        assert!(p.value().item() > 1e-4);
        // Moving the partner away lowers the loss: the gradient points outwards.
        let g = p.backward();
        let gx: f32 = g.get(&near).unwrap().data().chunks(3).map(|c| c[0]).sum();
        assert!(gx < 0.0, "{gx}");
    }

    #[test]
    fn transform_matches_rigid_apply() {
        let a = person(Vec3::new(0.2, 0.0, 0.3), 0.4, 5);
        let r = Rigid {
            r: Mat3::from_rotation_y(1.1),
            t: Vec3::new(0.5, 0.0, -0.2),
        };
        let moved = transform_joints(&a, &[r]).value();
        let src = a.value();
        for (p, q) in src.data().chunks(3).zip(moved.data().chunks(3)) {
            let e = r.apply(Vec3::from_slice(p));
            assert!((e - Vec3::from_slice(q)).length() < 1e-5);
        }
    }
}
