//! Learning-rate schedules.
//!
//! A schedule maps the number of optimiser steps already taken, `k = 0, 1, ...`,
//! to the learning rate of the next step, like a PyTorch `LambdaLR` whose
//! `scheduler.step()` is called after every `optimizer.step()`: the first step
//! uses `lr(0)`.

/// A learning-rate schedule with peak rate `lr`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum LrSchedule {
    /// The same rate for every step.
    Constant {
        /// The rate.
        lr: f64,
    },
    /// Linear decay to zero over `total_steps`, as DART trains its VAE and
    /// denoiser (METHOD-NOTES §1.4): `lr(k) = lr · (1 − k/total_steps)`, and zero
    /// from `k = total_steps` on.
    LinearToZero {
        /// The rate of the first step.
        lr: f64,
        /// Steps until the rate reaches zero.
        total_steps: u64,
    },
    /// Linear warm-up followed by a half-cosine decay to zero, in the form of
    /// `transformers.get_cosine_schedule_with_warmup`:
    /// `lr(k) = lr · k / warmup` for `k < warmup`, then
    /// `lr · ½ (1 + cos(π · (k − warmup) / (total − warmup)))`, zero after `total`.
    WarmupCosine {
        /// The peak rate, reached at the end of the warm-up.
        lr: f64,
        /// Warm-up steps.
        warmup_steps: u64,
        /// Total steps (warm-up included).
        total_steps: u64,
    },
}

impl LrSchedule {
    /// The learning rate of the step taken after `k` completed steps.
    pub fn lr(&self, k: u64) -> f64 {
        match *self {
            LrSchedule::Constant { lr } => lr,
            LrSchedule::LinearToZero { lr, total_steps } => {
                let k = k.min(total_steps) as f64;
                lr * (1.0 - k / total_steps.max(1) as f64)
            }
            LrSchedule::WarmupCosine {
                lr,
                warmup_steps,
                total_steps,
            } => {
                if k < warmup_steps {
                    return lr * k as f64 / warmup_steps as f64;
                }
                let span = total_steps.saturating_sub(warmup_steps).max(1) as f64;
                let progress = ((k - warmup_steps) as f64 / span).min(1.0);
                lr * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_and_linear_decay() {
        assert_eq!(LrSchedule::Constant { lr: 0.1 }.lr(12345), 0.1);
        let s = LrSchedule::LinearToZero {
            lr: 1e-4,
            total_steps: 4,
        };
        let want = [1e-4, 0.75e-4, 0.5e-4, 0.25e-4, 0.0, 0.0];
        for (k, w) in want.iter().enumerate() {
            assert!(
                (s.lr(k as u64) - w).abs() < 1e-18,
                "step {k}: {}",
                s.lr(k as u64)
            );
        }
    }

    #[test]
    fn warmup_then_cosine() {
        let s = LrSchedule::WarmupCosine {
            lr: 1.0,
            warmup_steps: 4,
            total_steps: 12,
        };
        assert_eq!(s.lr(0), 0.0);
        assert_eq!(s.lr(2), 0.5);
        assert_eq!(s.lr(4), 1.0);
        // Halfway through the decay, cos(π/2) = 0 leaves half the peak.
        assert!((s.lr(8) - 0.5).abs() < 1e-12);
        assert!(s.lr(12).abs() < 1e-12);
        assert!(s.lr(100).abs() < 1e-12);
        for k in 4..12 {
            assert!(s.lr(k + 1) < s.lr(k), "not decreasing at {k}");
        }
    }
}
