//! VAE input windows (paper §3.2, App. B.1): one scene window cut into the motion
//! VAE's W-wide windows, their normalisation statistics, and stacking into batches.
//!
//! A CLS window is one person's `[H, D]` history and `[K, D]` future in that person's
//! own canonical frame; a JMLS window concatenates persons 1 and 2 per frame, person 2
//! moved into person 1's frame (W = 2·D). Rows are normalised with the model's
//! [`NormStats`] before they enter [`crate::hint::vae::MotionVae`].

// Feature indices are the natural loop variables here.
#![allow(clippy::needless_range_loop)]

use crate::hint::canonical::{Rigid, SceneWindow, H, K};
use crate::hint::dataset::Clip;
use crate::hint::features::D;
use crate::hint::vae::LatentSpace;
use crate::nn::checkpoint::NormStats;
use crate::tensor::Tensor;

/// `(x − mean) / std` over rows of the statistics' width.
pub fn normalize_rows(stats: &NormStats, x: &mut [f32]) {
    let w = stats.mean.len();
    for row in x.chunks_exact_mut(w) {
        for k in 0..w {
            row[k] = (row[k] - stats.mean[k]) / stats.std[k];
        }
    }
}

/// `x · std + mean` over rows of the statistics' width.
pub fn denormalize_rows(stats: &NormStats, x: &mut [f32]) {
    let w = stats.mean.len();
    for row in x.chunks_exact_mut(w) {
        for k in 0..w {
            row[k] = row[k] * stats.std[k] + stats.mean[k];
        }
    }
}

/// One VAE input window, de-normalised: `[H, W]` history, `[K, W]` future, and the
/// canonical transform (world → the window's frame).
#[derive(Clone, Debug)]
pub struct VaeWindow {
    /// `[H, W]`.
    pub history: Vec<f32>,
    /// `[K, W]`.
    pub future: Vec<f32>,
    /// World → window frame.
    pub transform: Rigid,
    /// Which persons of the scene the window holds (`[i]` for CLS, `[0, 1]` for JMLS).
    pub persons: Vec<usize>,
}

/// The VAE windows of one scene window: every person's own window (CLS), or persons 1
/// and 2 in person 1's frame (JMLS; further persons are left out).
pub fn vae_windows(w: &SceneWindow, latent: LatentSpace) -> Vec<VaeWindow> {
    match latent {
        LatentSpace::Canonical => w
            .persons
            .iter()
            .enumerate()
            .map(|(i, p)| VaeWindow {
                history: p.history().to_vec(),
                future: p.future().to_vec(),
                transform: p.transform,
                persons: vec![i],
            })
            .collect(),
        LatentSpace::Joint => {
            let mut second = w.persons[1].features.clone();
            w.relative[0][1].apply_features(&mut second);
            let first = &w.persons[0].features;
            let mut rows = Vec::with_capacity(first.len() * 2);
            for (a, b) in first.chunks_exact(D).zip(second.chunks_exact(D)) {
                rows.extend_from_slice(a);
                rows.extend_from_slice(b);
            }
            vec![VaeWindow {
                history: rows[..H * 2 * D].to_vec(),
                future: rows[H * 2 * D..].to_vec(),
                transform: w.persons[0].transform,
                persons: vec![0, 1],
            }]
        }
    }
}

/// Normalisation statistics of the W-wide windows of `clips` (and their mirrored
/// copies): the data module's per-person statistics for CLS; for JMLS the same
/// accumulation over the joint windows (person 2 lives in person 1's frame, so its
/// channels get their own statistics). Constant channels (std < 1e-4) get std 1.
pub fn window_stats(clips: &[Clip], latent: LatentSpace) -> NormStats {
    if latent == LatentSpace::Canonical {
        let s = crate::hint::dataset::NormStats::compute(clips);
        return NormStats {
            mean: s.mean,
            std: s.std,
        };
    }
    let w = D * latent.persons();
    let (mut sum, mut sq, mut n) = (vec![0.0f64; w], vec![0.0f64; w], 0usize);
    for c in clips {
        for clip in [c.clone(), c.mirrored()] {
            for s in clip.window_starts() {
                for vw in vae_windows(&clip.window(s), latent) {
                    for row in vw.history.chunks_exact(w).chain(vw.future.chunks_exact(w)) {
                        for (k, &v) in row.iter().enumerate() {
                            sum[k] += v as f64;
                            sq[k] += (v as f64) * (v as f64);
                        }
                        n += 1;
                    }
                }
            }
        }
    }
    let (mean, std) = crate::hint::dataset::mean_std(&sum, &sq, n);
    NormStats { mean, std }
}

/// Stacks windows into normalised `[B, H, W]` history and `[B, K, W]` future tensors.
pub fn stack_windows(model_stats: &NormStats, windows: &[&VaeWindow]) -> (Tensor, Tensor) {
    let w = model_stats.mean.len();
    let mut h = Vec::with_capacity(windows.len() * H * w);
    let mut f = Vec::with_capacity(windows.len() * K * w);
    for x in windows {
        h.extend_from_slice(&x.history);
        f.extend_from_slice(&x.future);
    }
    normalize_rows(model_stats, &mut h);
    normalize_rows(model_stats, &mut f);
    let b = windows.len();
    (
        Tensor::from_vec(h, &[b, H, w]),
        Tensor::from_vec(f, &[b, K, w]),
    )
}
