//! Seam blending of generated windows (a post-process beside the paper, like
//! [`crate::hint::bone_projection`]; on by default, [`crate::hint::generate::Generator::set_seam_blend`]).
//!
//! Why: in the features the last history frame's velocity channel is the step to the
//! first future frame (`v_{H−1} = p_H − p_{H−1}`), so a window that continues its history
//! has its first decoded frame at `h_{H−1} + v_{H−1}`. The small CPU models miss that point
//! by a centimetre or two at every window boundary: measured on a 300-frame two-person
//! rollout, the pelvis step across a seam is 3× the other steps (0.62 against 0.20 m/s)
//! and the joint jerk of stencils that cross a seam is 7× the jerk inside a window (1365
//! against 196 m/s³; the ground truth's is 269). Inside a window the motion is as smooth
//! as the data, so the jump, not the motion, is what makes rollouts jerky.
//!
//! What: per joint, the offset `δ = (h_{H−1} + v_{H−1}) − f_0` between where the history
//! says the first frame is and where it was decoded is added to the first frames with a
//! linearly falling weight, `f_t += δ · max(0, 1 − t / L)` with `L =` [`BLEND_FRAMES`], and
//! the velocity channels are recomputed from the moved positions. A window that already
//! continues its history (`δ = 0`) is left exactly as decoded; frames from `L` on are
//! never moved, so the model's motion inside the window is kept. Layout: frames are rows
//! of D = 262 de-normalised features in the person's current canonical frame.

use crate::hint::features::{D, VEL};
use crate::hint::skeleton::J;

/// Frames over which the seam offset fades out (half a window).
pub const BLEND_FRAMES: usize = 8;

/// Blends the seam between `history` `[H, D]` and `future` `[K, D]` in place (module docs).
pub fn blend_seam(history: &[f32], future: &mut [f32]) {
    assert!(
        history.len() >= D
            && history.len().is_multiple_of(D)
            && future.len().is_multiple_of(D)
            && !future.is_empty(),
        "blend_seam: history {} / future {} values are not non-empty rows of {D}",
        history.len(),
        future.len()
    );
    let last = &history[history.len() - D..];
    let mut delta = [0.0f32; 3 * J];
    for (c, d) in delta.iter_mut().enumerate() {
        *d = last[c] + last[VEL + c] - future[c];
    }
    let frames = future.len() / D;
    // The successor of the last frame, as decoded, anchors its recomputed velocity.
    let tail: Vec<f32> = {
        let row = &future[(frames - 1) * D..];
        (0..3 * J).map(|c| row[c] + row[VEL + c]).collect()
    };
    for (t, row) in future.chunks_exact_mut(D).enumerate() {
        let w = (1.0 - t as f32 / BLEND_FRAMES as f32).max(0.0);
        if w > 0.0 {
            for c in 0..3 * J {
                row[c] += w * delta[c];
            }
        }
    }
    for t in 0..frames {
        for c in 0..3 * J {
            let next = if t + 1 < frames {
                future[(t + 1) * D + c]
            } else {
                tail[c]
            };
            future[t * D + VEL + c] = next - future[t * D + c];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hint::canonical::{H, K};
    use crate::hint::features::ROT;

    /// `[frames, D]` rows from frame `t0` on, every position channel moving at its own
    /// constant speed (shifted by `offset`), with consistent velocity channels.
    fn moving(t0: usize, frames: usize, offset: f32) -> Vec<f32> {
        let mut out = vec![0.0; frames * D];
        for t in 0..frames {
            for c in 0..3 * J {
                let speed = 0.01 * (c % 7) as f32;
                let p = |t: usize| 0.1 * c as f32 + speed * t as f32;
                out[t * D + c] = p(t0 + t) + offset;
                out[t * D + VEL + c] = p(t0 + t + 1) - p(t0 + t);
            }
            out[t * D + ROT] = 0.7; // a rotation channel stays untouched
        }
        out
    }

    #[test]
    fn a_continuing_window_is_unchanged_and_a_jump_is_blended_away() {
        let history = moving(0, H, 0.0);
        let mut same = moving(H, K, 0.0);
        let before = same.clone();
        blend_seam(&history, &mut same);
        let worst = same
            .iter()
            .zip(&before)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-6, "a continuing window moved by {worst}");

        // Decoded 5 cm off: the first frame lands where the history points, frames from
        // BLEND_FRAMES on stay as decoded, velocities match the moved positions.
        let mut jumped = moving(H, K, 0.05);
        let decoded = jumped.clone();
        blend_seam(&history, &mut jumped);
        for c in 0..3 * J {
            let want = history[(H - 1) * D + c] + history[(H - 1) * D + VEL + c];
            assert!((jumped[c] - want).abs() < 1e-6, "channel {c}");
            for t in BLEND_FRAMES..K {
                assert_eq!(jumped[t * D + c], decoded[t * D + c]);
            }
            for t in 0..K - 1 {
                let v = jumped[(t + 1) * D + c] - jumped[t * D + c];
                assert!((jumped[t * D + VEL + c] - v).abs() < 1e-6);
            }
        }
        assert!(jumped.chunks_exact(D).all(|r| r[ROT] == 0.7));
    }
}
