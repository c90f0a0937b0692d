//! Reconstruction metrics of the motion VAE on a held-out split (Table 3): `hint eval vae`.
//!
//! Every window (H ground-truth history frames + K future frames, starts 0, K, 2K, …)
//! of every clip of the split is encoded with the ground-truth history, decoded from
//! z = μ (no sampling noise), de-normalised and moved back to the world with the
//! window's canonical transform ([`MotionVae::to_world`]). CLS reconstructs each person
//! in their own window; JMLS reconstructs persons 1 and 2 together in person 1's frame.
//!
//! - **MPJPE** (metres): mean over the K future frames and 22 joints of the Euclidean
//!   distance between decoded and ground-truth world joints, per person.
//! - **MROE** (radians): for each future frame, the relative orientation of the pair is
//!   the signed yaw angle from person 1's facing direction to person 2's (facing as in
//!   [`facing`]: up × the hip axis, horizontal); MROE is the mean absolute difference,
//!   wrapped to [−π, π], between that angle on the decoded and on the ground-truth
//!   poses. It measures whether the pair's mutual orientation survives reconstruction.

use crate::autograd::{no_grad, Var};
use crate::hint::canonical::K;
use crate::hint::dataset::Clip;
use crate::hint::features::facing;
use crate::hint::skeleton::{Pose, J};
use crate::hint::train_vae::load_datasets;
use crate::hint::vae::{normalize_rows, stack_windows, vae_windows, MotionVae, VaeWindow};
use crate::nn::module::Ctx;
use clap::{Args, Subcommand};
use serde::Serialize;
use std::path::PathBuf;

/// `hint eval …`.
#[derive(Subcommand)]
pub enum EvalCommand {
    /// Reconstruction MPJPE/MROE of one or more VAEs (CLS and JMLS side by side).
    Vae(EvalVaeArgs),
}

/// `hint eval vae` arguments.
#[derive(Args, Debug)]
pub struct EvalVaeArgs {
    /// Model folders (`OUT/model` of `hint train vae`), repeatable.
    #[arg(long, num_args = 1.., required = true)]
    pub model: Vec<PathBuf>,
    /// Data folders, repeatable; each is reported as its own dataset.
    #[arg(long, num_args = 1.., default_values = ["../shared/data/cmu-salsa", "../shared/data/cmu-interaction"])]
    pub data: Vec<PathBuf>,
    /// Held-out split: val or test.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Also write the rows as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// One row of the table: one model on one dataset.
#[derive(Clone, Debug, Serialize)]
pub struct EvalRow {
    /// Model folder.
    pub model: String,
    /// `canonical` or `joint`.
    pub latent: String,
    /// Dataset (folder name).
    pub dataset: String,
    /// Scene windows evaluated.
    pub windows: usize,
    /// MPJPE of person 1 and person 2, metres.
    pub mpjpe_person: [f64; 2],
    /// Mean of the two.
    pub mpjpe: f64,
    /// MROE, radians.
    pub mroe: f64,
}

/// Runs `hint eval vae`.
pub fn run(cmd: EvalCommand) -> Result<(), String> {
    let EvalCommand::Vae(a) = cmd;
    let split = match a.split.as_str() {
        "val" => 1,
        "test" => 2,
        s => return Err(format!("--split {s:?}: expected `val` or `test`")),
    };
    let datasets = load_datasets(&a.data)?;
    let mut rows = Vec::new();
    for dir in &a.model {
        let model = MotionVae::load(dir)?;
        for d in &datasets {
            let clips = if split == 1 { &d.val } else { &d.test };
            let (mpjpe_person, mroe, windows) = evaluate(&model, clips);
            rows.push(EvalRow {
                model: dir.display().to_string(),
                latent: model.config.latent.name().to_string(),
                dataset: d.name.clone(),
                windows,
                mpjpe_person,
                mpjpe: 0.5 * (mpjpe_person[0] + mpjpe_person[1]),
                mroe,
            });
        }
    }
    println!("{}", markdown(&rows));
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
        crate::hint::io::write_atomic(p, text.as_bytes())?;
    }
    Ok(())
}

/// The rows as a Markdown table.
pub fn markdown(rows: &[EvalRow]) -> String {
    let mut s = String::from(
        "| model | latent | dataset | windows | MPJPE p1 (m) | MPJPE p2 (m) | MPJPE (m) | MROE (rad) |\n|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
            r.model,
            r.latent,
            r.dataset,
            r.windows,
            r.mpjpe_person[0],
            r.mpjpe_person[1],
            r.mpjpe,
            r.mroe
        ));
    }
    s
}

/// Normalised reconstructions `[K, W]` of `windows` (ground-truth history, z = μ, eval
/// mode), in batches of 64.
pub fn reconstruct(model: &MotionVae, windows: &[VaeWindow]) -> Vec<Vec<f32>> {
    let refs: Vec<&VaeWindow> = windows.iter().collect();
    let per = K * model.config.feature_dim;
    let mut out = Vec::with_capacity(windows.len());
    for chunk in refs.chunks(64) {
        let (h, f) = stack_windows(&model.stats, chunk);
        let y = no_grad(|| {
            let ctx = Ctx::eval();
            let hv = Var::constant(h);
            let (mu, _) = model.encode(&ctx, &hv, &Var::constant(f));
            model.decode(&ctx, &mu, &hv)
        });
        out.extend(y.value().data().chunks_exact(per).map(|c| c.to_vec()));
    }
    out
}

/// Decoded and ground-truth world joints of one window, one `[K]` list per person.
pub fn decoded_poses(
    model: &MotionVae,
    w: &VaeWindow,
    pred: &[f32],
) -> (Vec<Vec<Pose>>, Vec<Vec<Pose>>) {
    let mut gt = w.future.clone();
    normalize_rows(&model.stats, &mut gt);
    (
        model.to_world(pred, &w.transform),
        model.to_world(&gt, &w.transform),
    )
}

/// Per-person MPJPE of one window.
pub struct WindowMetrics {
    /// MPJPE per person of the window, metres.
    pub mpjpe: Vec<f64>,
}

/// MPJPE of one decoded window against its ground truth.
pub fn window_metrics(model: &MotionVae, w: &VaeWindow, pred: &[f32]) -> WindowMetrics {
    let (p, g) = decoded_poses(model, w, pred);
    WindowMetrics {
        mpjpe: p.iter().zip(&g).map(|(a, b)| mpjpe(a, b)).collect(),
    }
}

/// Mean per-joint position error between two pose lists.
pub fn mpjpe(a: &[Pose], b: &[Pose]) -> f64 {
    let mut s = 0.0f64;
    for (x, y) in a.iter().zip(b) {
        for j in 0..J {
            s += (x[j] - y[j]).length() as f64;
        }
    }
    s / (a.len().max(1) * J) as f64
}

/// Signed yaw angle (about +Y) from person 1's facing to person 2's.
fn relative_yaw(p1: &Pose, p2: &Pose) -> f64 {
    let (a, b) = (facing(p1), facing(p2));
    // For horizontal vectors, (a × b)·Y = a.z b.x − a.x b.z.
    let cross = a.z * b.x - a.x * b.z;
    (cross as f64).atan2(a.dot(b) as f64)
}

/// MROE between decoded and ground-truth pairs (module docs).
pub fn mroe(pred: [&[Pose]; 2], gt: [&[Pose]; 2]) -> f64 {
    let n = pred[0].len().max(1);
    let mut s = 0.0;
    for t in 0..pred[0].len() {
        let d = relative_yaw(&pred[0][t], &pred[1][t]) - relative_yaw(&gt[0][t], &gt[1][t]);
        let wrapped = (d + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
            - std::f64::consts::PI;
        s += wrapped.abs();
    }
    s / n as f64
}

/// MPJPE of persons 1 and 2, MROE and the number of scene windows over `clips`.
pub fn evaluate(model: &MotionVae, clips: &[Clip]) -> ([f64; 2], f64, usize) {
    let latent = model.config.latent;
    let (mut m, mut r, mut n) = ([0.0f64; 2], 0.0f64, 0usize);
    for c in clips {
        let scene_windows: Vec<Vec<VaeWindow>> = c
            .window_starts()
            .into_iter()
            .map(|s| vae_windows(&c.window(s), latent))
            .collect();
        let flat: Vec<VaeWindow> = scene_windows.iter().flatten().cloned().collect();
        let preds = reconstruct(model, &flat);
        let mut i = 0;
        for sw in &scene_windows {
            // World poses of persons 1 and 2 in this scene window.
            let mut pred_p: Vec<Vec<Pose>> = vec![Vec::new(); 2];
            let mut gt_p: Vec<Vec<Pose>> = vec![Vec::new(); 2];
            for w in sw {
                let (p, g) = decoded_poses(model, w, &preds[i]);
                i += 1;
                for ((person, pp), gg) in w.persons.iter().zip(p).zip(g) {
                    if *person < 2 {
                        pred_p[*person] = pp;
                        gt_p[*person] = gg;
                    }
                }
            }
            for k in 0..2 {
                m[k] += mpjpe(&pred_p[k], &gt_p[k]);
            }
            r += mroe([&pred_p[0], &pred_p[1]], [&gt_p[0], &gt_p[1]]);
            n += 1;
        }
    }
    let d = n.max(1) as f64;
    ([m[0] / d, m[1] / d], r / d, n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Quat, Vec3};

    fn pose_facing(yaw: f32) -> Pose {
        let q = Quat::from_rotation_y(yaw);
        let mut p = [Vec3::ZERO; J];
        // Hips along ±X so the rest pose faces +Z (facing = up × (r_hip − l_hip)).
        p[1] = q * Vec3::new(0.1, 0.9, 0.0);
        p[2] = q * Vec3::new(-0.1, 0.9, 0.0);
        p
    }

    #[test]
    fn mroe_measures_relative_yaw_error_and_ignores_common_rotation() {
        let gt = [vec![pose_facing(0.0)], vec![pose_facing(1.0)]];
        // Both turned by the same 0.7 rad: no relative error.
        let same = [vec![pose_facing(0.7)], vec![pose_facing(1.7)]];
        assert!(mroe([&same[0], &same[1]], [&gt[0], &gt[1]]) < 1e-5);
        // Person 2 off by 0.3 rad.
        let off = [vec![pose_facing(0.0)], vec![pose_facing(1.3)]];
        assert!((mroe([&off[0], &off[1]], [&gt[0], &gt[1]]) - 0.3).abs() < 1e-4);
        // Wrapping: 3.0 vs −3.0 is 0.283 rad apart, not 6.
        let a = [vec![pose_facing(0.0)], vec![pose_facing(3.0)]];
        let b = [vec![pose_facing(0.0)], vec![pose_facing(-3.0)]];
        let e = mroe([&a[0], &a[1]], [&b[0], &b[1]]);
        assert!((e - (2.0 * std::f64::consts::PI - 6.0)).abs() < 1e-4, "{e}");
        assert!(mpjpe(&gt[0], &gt[0]) == 0.0);
    }
}
