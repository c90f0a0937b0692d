//! The diffusion timestep embedder of MDM/DART: the sinusoidal table row of
//! timestep `t`, then `Linear → SiLU → Linear` (METHOD-NOTES §2.1).
//!
//! Names follow MDM's `time_embed = nn.Sequential(Linear, SiLU, Linear)`:
//! `time_embed.0` and `time_embed.2`.

use super::embedding::SinusoidalPositionalEncoding;
use super::linear::Linear;
use super::module::{Module, ParamVisitor};
use crate::autograd::Var;
use crate::tensor::SeededRng;

/// `t ↦ Linear₂(SiLU(Linear₁(sinusoid(t))))`, `[B] → [B, C]`.
pub struct TimestepEmbedder {
    table: SinusoidalPositionalEncoding,
    /// `Linear(C → C)` on the sinusoid.
    pub fc1: Linear,
    /// `Linear(C → C)` after the SiLU.
    pub fc2: Linear,
    max_t: usize,
}

impl TimestepEmbedder {
    /// An embedder of width `dim` for timesteps `0..max_t` (DART: 5000).
    pub fn new(dim: usize, max_t: usize, rng: &mut SeededRng) -> TimestepEmbedder {
        TimestepEmbedder {
            table: SinusoidalPositionalEncoding::new(max_t, dim),
            fc1: Linear::new(dim, dim, true, rng),
            fc2: Linear::new(dim, dim, true, rng),
            max_t,
        }
    }

    /// The embeddings `[B, C]` of integer timesteps `t` (one per batch entry).
    /// Panics on a timestep outside `0..max_t` (timesteps come from the
    /// sampler, not from users).
    pub fn forward(&self, t: &[usize]) -> Var {
        if let Some(&bad) = t.iter().find(|&&s| s >= self.max_t) {
            panic!(
                "TimestepEmbedder: timestep {bad} is outside 0..{}",
                self.max_t
            );
        }
        let s = self.table.rows(t);
        self.fc2.forward(&self.fc1.forward(&s).silu())
    }
}

impl Module for TimestepEmbedder {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.child("time_embed.0", &self.fc1);
        v.child("time_embed.2", &self.fc2);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::embedding::sinusoid_table;
    use crate::nn::module::named_params;

    #[test]
    fn embeds_the_sinusoid_row_through_the_mlp() {
        let e = TimestepEmbedder::new(4, 10, &mut SeededRng::new(1));
        let y = e.forward(&[3, 7]);
        assert_eq!(y.shape(), &[2, 4]);
        let row = crate::tensor::Tensor::from_slice(&sinusoid_table(10, 4).data()[28..32], &[1, 4]);
        let want = e
            .fc2
            .forward(&e.fc1.forward(&Var::constant(row)).silu())
            .value();
        assert_eq!(&y.value().data()[4..], want.data());
        let names: Vec<String> = named_params(&e, "denoiser.embed_timestep")
            .into_iter()
            .map(|p| p.0)
            .collect();
        assert_eq!(names[0], "denoiser.embed_timestep.time_embed.0.weight");
        assert_eq!(names[3], "denoiser.embed_timestep.time_embed.2.bias");
        let g = y.sum().backward();
        assert!(g.get(&e.fc1.weight).is_some());
    }
}
