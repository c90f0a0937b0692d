//! Weight initialisers with PyTorch's formulas, drawn from a [`SeededRng`].
//!
//! Fans follow `torch.nn.init._calculate_fan_in_and_fan_out` for a weight
//! stored `[out, in]`: `fan_in = in`, `fan_out = out` (for a packed attention
//! projection `[3E, E]` that gives `fan_out = 3E`).

use crate::tensor::{SeededRng, Tensor};

/// `U(−bound, bound)` of `shape`.
pub fn uniform(shape: &[usize], bound: f32, rng: &mut SeededRng) -> Tensor {
    let n = crate::tensor::numel(shape);
    Tensor::from_vec(rng.uniform_vec(n, -bound, bound), shape)
}

/// `N(0, std²)` of `shape`.
pub fn normal(shape: &[usize], std: f32, rng: &mut SeededRng) -> Tensor {
    let n = crate::tensor::numel(shape);
    Tensor::from_vec(
        rng.normal_vec(n).into_iter().map(|x| x * std).collect(),
        shape,
    )
}

/// PyTorch's default `nn.Linear` weight init, `kaiming_uniform_(a = √5)`:
/// gain `√(2 / (1 + a²)) = √(1/3)`, std `gain / √fan_in`, bound `√3 · std`,
/// which simplifies to `U(−1/√fan_in, 1/√fan_in)`.
pub fn kaiming_uniform_a_sqrt5(
    out_features: usize,
    in_features: usize,
    rng: &mut SeededRng,
) -> Tensor {
    let gain = (2.0f64 / (1.0 + 5.0)).sqrt();
    let bound = (3.0f64).sqrt() * gain / (in_features as f64).sqrt();
    uniform(&[out_features, in_features], bound as f32, rng)
}

/// `xavier_uniform_` (gain 1) of a `[out, in]` weight:
/// `U(−b, b)` with `b = √(6 / (fan_in + fan_out))`.
pub fn xavier_uniform(out_features: usize, in_features: usize, rng: &mut SeededRng) -> Tensor {
    let bound = (6.0f64 / (in_features + out_features) as f64).sqrt();
    uniform(&[out_features, in_features], bound as f32, rng)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs(t: &Tensor) -> f32 {
        t.data().iter().fold(0.0, |m, x| m.max(x.abs()))
    }

    #[test]
    fn bounds_match_pytorch_formulas() {
        let mut rng = SeededRng::new(3);
        let w = kaiming_uniform_a_sqrt5(64, 100, &mut rng);
        // 1/√100 = 0.1, and 6400 samples come within 1% of the bound.
        let m = max_abs(&w);
        assert!(m <= 0.1 && m > 0.099, "{m}");
        let x = xavier_uniform(24, 8, &mut rng);
        let b = (6.0f32 / 32.0).sqrt();
        let m = max_abs(&x);
        assert!(m <= b && m > 0.95 * b, "{m} vs {b}");
        let var = x.data().iter().map(|v| v * v).sum::<f32>() / x.numel() as f32;
        // A uniform on (−b, b) has variance b²/3 = 2/(fan_in+fan_out).
        assert!((var - 2.0 / 32.0).abs() < 0.012, "{var}");
    }
}
