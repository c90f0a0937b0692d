//! Exponential moving average of the weights.
//!
//! DART keeps an EMA copy of every weight with decay 0.999 and saves that copy
//! (METHOD-NOTES §1.4, §2.3); HINT's training follows it. After each optimiser
//! step every shadow value moves a fraction `1 − decay` towards the parameter:
//!
//! ```text
//! shadow ← shadow − (1 − decay) · (shadow − param)
//! ```
//!
//! which equals `decay·shadow + (1 − decay)·param` but leaves a shadow that
//! already equals its parameter exactly unchanged.

use super::params::NamedTensors;
use crate::tensor::Tensor;

/// The EMA copy of a set of named parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Ema {
    decay: f64,
    shadow: NamedTensors,
}

impl Ema {
    /// Starts the average at the current values of `params`. Panics unless
    /// `0 ≤ decay ≤ 1`.
    pub fn new(decay: f64, params: &NamedTensors) -> Ema {
        assert!(
            (0.0..=1.0).contains(&decay),
            "Ema::new: decay {decay} is not in [0, 1]"
        );
        Ema {
            decay,
            shadow: params.clone(),
        }
    }

    /// Rebuilds an average from a saved shadow copy (checkpoint resume).
    pub fn from_shadow(decay: f64, shadow: NamedTensors) -> Ema {
        let mut e = Ema::new(decay, &NamedTensors::new());
        e.shadow = shadow;
        e
    }

    /// The decay.
    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// The averaged weights.
    pub fn shadow(&self) -> &NamedTensors {
        &self.shadow
    }

    /// Moves the shadow of parameter `name` towards `value`. Panics if `name`
    /// is unknown or its shape differs (both are programming errors).
    pub fn update_one(&mut self, name: &str, value: &Tensor) {
        let w = (1.0 - self.decay) as f32;
        let s = self
            .shadow
            .get_mut(name)
            .unwrap_or_else(|| panic!("Ema::update_one: unknown parameter `{name}`"));
        assert_eq!(
            s.shape(),
            value.shape(),
            "Ema::update_one: `{name}` has shape {:?} but the shadow {:?}",
            value.shape(),
            s.shape()
        );
        for (s, &p) in s.data_mut().iter_mut().zip(value.data()) {
            *s -= w * (*s - p);
        }
    }

    /// Moves every shadow towards its parameter in `params`.
    pub fn update(&mut self, params: &NamedTensors) {
        for (name, value) in params.iter() {
            self.update_one(name, value);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn follows_the_geometric_average() {
        let mut p = NamedTensors::new();
        p.insert("w", Tensor::from_slice(&[0.0, 1.0], &[2]));
        let mut ema = Ema::new(0.9, &p);
        // Hold the parameter at 1 for n steps: the shadow of the first entry
        // becomes 1 − 0.9^n, the second stays exactly 1.
        *p.get_mut("w").expect("w") = Tensor::ones(&[2]);
        for _ in 0..10 {
            ema.update(&p);
        }
        let s = ema.shadow().get("w").expect("w").data().to_vec();
        assert!(
            (s[0] as f64 - (1.0 - 0.9f64.powi(10))).abs() < 1e-6,
            "{s:?}"
        );
        assert_eq!(s[1], 1.0);
    }

    #[test]
    #[should_panic(expected = "unknown parameter")]
    fn unknown_names_are_a_programming_error() {
        let mut ema = Ema::new(0.5, &NamedTensors::new());
        ema.update_one("nope", &Tensor::zeros(&[1]));
    }
}
