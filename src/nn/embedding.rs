//! Lookup tables: `Embedding`, learned and sinusoidal positional encodings.
//!
//! Shapes: B batch, T positions (frames or tokens), C channels.

use super::init;
use super::module::{Module, ParamVisitor};
use crate::autograd::Var;
use crate::tensor::{SeededRng, Tensor};

/// `nn.Embedding`: row `i` of `weight` `[num, C]` is the vector of index `i`.
pub struct Embedding {
    /// `[num, C]`, initialised `N(0, 1)` as in PyTorch.
    pub weight: Var,
}

impl Embedding {
    /// A table of `num` vectors of width `dim`, drawn from `N(0, 1)`.
    pub fn new(num: usize, dim: usize, rng: &mut SeededRng) -> Embedding {
        Embedding {
            weight: Var::param(init::normal(&[num, dim], 1.0, rng)),
        }
    }

    /// The vectors of `indices`, laid out as `shape` followed by `C` (so
    /// `shape = [B, T]` gives `[B, T, C]`). Panics on an index past the table
    /// (ids are produced by the library's own tokeniser, not by users).
    pub fn forward(&self, indices: &[usize], shape: &[usize]) -> Var {
        let num = self.weight.shape()[0];
        if let Some(&bad) = indices.iter().find(|&&i| i >= num) {
            panic!("Embedding: index {bad} is outside the table of {num}");
        }
        let mut out_shape = shape.to_vec();
        out_shape.push(self.weight.shape()[1]);
        self.weight.index_select(0, indices).reshape(&out_shape)
    }
}

impl Module for Embedding {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.param("weight", &self.weight);
    }
}

/// DART's learned positional encoding (`PositionEmbeddingLearned1D`): a table
/// added to the sequence. Stored `[max_len, 1, C]` as DART stores it (its
/// sequence-first layout), initialised `U(0, 1)` (METHOD-NOTES §1.2).
pub struct LearnedPositionalEncoding {
    /// `[max_len, 1, C]`.
    pub pe: Var,
}

impl LearnedPositionalEncoding {
    /// A table for up to `max_len` positions of width `dim`.
    pub fn new(max_len: usize, dim: usize, rng: &mut SeededRng) -> LearnedPositionalEncoding {
        let t = Tensor::from_vec(rng.uniform_vec(max_len * dim, 0.0, 1.0), &[max_len, 1, dim]);
        LearnedPositionalEncoding { pe: Var::param(t) }
    }

    /// `x + pe[:T]` for `x` of shape `[B, T, C]`.
    pub fn forward(&self, x: &Var) -> Var {
        let (max_len, c) = (self.pe.shape()[0], self.pe.shape()[2]);
        let s = x.shape();
        assert!(
            s.len() == 3 && s[1] <= max_len && s[2] == c,
            "LearnedPositionalEncoding: input {s:?} is not [B, T<={max_len}, {c}]"
        );
        x.add(&self.pe.narrow(0, 0, s[1]).reshape(&[s[1], c]))
    }
}

impl Module for LearnedPositionalEncoding {
    fn visit_params(&self, v: &mut ParamVisitor) {
        v.param("pe", &self.pe);
    }
}

/// The fixed sinusoidal table of "Attention is all you need" (used by
/// MDM/DART for positions and diffusion timesteps), `[max_len, C]`:
/// `pe[p, 2i] = sin(p · ω_i)`, `pe[p, 2i+1] = cos(p · ω_i)`,
/// `ω_i = 10000^(−2i/C)`. Computed in `f64` and rounded once, so large
/// positions keep full precision. Panics if `dim` is odd.
pub fn sinusoid_table(max_len: usize, dim: usize) -> Tensor {
    assert!(dim.is_multiple_of(2), "sinusoid_table: width {dim} is odd");
    let mut data = vec![0.0f32; max_len * dim];
    for p in 0..max_len {
        for i in 0..dim / 2 {
            let omega = (-(2.0 * i as f64) * (10000f64).ln() / dim as f64).exp();
            let a = p as f64 * omega;
            data[p * dim + 2 * i] = a.sin() as f32;
            data[p * dim + 2 * i + 1] = a.cos() as f32;
        }
    }
    Tensor::from_vec(data, &[max_len, dim])
}

/// A fixed (not trained) sinusoidal positional encoding added to `[B, T, C]`.
/// It has no parameters, so it is not in checkpoints (PyTorch keeps it as a
/// buffer; load such a state dict with `strict=False` or drop the `pe` key).
pub struct SinusoidalPositionalEncoding {
    table: Var,
}

impl SinusoidalPositionalEncoding {
    /// The table for up to `max_len` positions of width `dim`.
    pub fn new(max_len: usize, dim: usize) -> SinusoidalPositionalEncoding {
        SinusoidalPositionalEncoding {
            table: Var::constant(sinusoid_table(max_len, dim)),
        }
    }

    /// Rows `positions` of the table, `[len, C]` (the timestep embedder's input).
    pub fn rows(&self, positions: &[usize]) -> Var {
        self.table.index_select(0, positions)
    }

    /// `x + pe[:T]` for `x` of shape `[B, T, C]`.
    pub fn forward(&self, x: &Var) -> Var {
        let (max_len, c) = (self.table.shape()[0], self.table.shape()[1]);
        let s = x.shape();
        assert!(
            s.len() == 3 && s[1] <= max_len && s[2] == c,
            "SinusoidalPositionalEncoding: input {s:?} is not [B, T<={max_len}, {c}]"
        );
        x.add(&self.table.narrow(0, 0, s[1]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::nn::module::named_params;

    #[test]
    fn embedding_picks_rows_and_scatters_gradients() {
        let mut rng = SeededRng::new(1);
        let e = Embedding::new(5, 3, &mut rng);
        let y = e.forward(&[4, 0, 4, 2], &[2, 2]);
        assert_eq!(y.shape(), &[2, 2, 3]);
        let w = e.weight.value();
        assert_eq!(&y.value().data()[..3], &w.data()[12..15]);
        let g = y.sum().backward();
        let gw = g.get(&e.weight).expect("grad");
        // Row 4 is used twice, row 1 and 3 never.
        assert_eq!(&gw.data()[12..15], &[2.0; 3]);
        assert_eq!(&gw.data()[3..6], &[0.0; 3]);
        assert_eq!(named_params(&e, "tok")[0].0, "tok.weight");
    }

    #[test]
    fn sinusoid_table_values() {
        let t = sinusoid_table(3, 4);
        // Position 1, pair 1: ω = 10000^(-2/4) = 0.01.
        assert!((t.data()[4 + 2] - 0.01f32.sin()).abs() < 1e-7);
        assert!((t.data()[4 + 3] - 0.01f32.cos()).abs() < 1e-7);
        assert_eq!(&t.data()[..4], &[0.0, 1.0, 0.0, 1.0]);
    }

    #[test]
    fn positional_encodings_add_the_first_t_rows() {
        let mut rng = SeededRng::new(2);
        let pe = LearnedPositionalEncoding::new(6, 4, &mut rng);
        let x = Tensor::randn(&[2, 3, 4], 3);
        let y = pe.forward(&Var::constant(x.clone()));
        let table = pe.pe.value();
        assert_eq!(
            y.value().data()[4 * 3 + 5],
            x.data()[12 + 5] + table.data()[5]
        );
        assert_gradients(
            "learned pe",
            |v| LearnedPositionalEncoding { pe: v[1].clone() }.forward(&v[0]),
            &[&x, &table],
        );
        let s = SinusoidalPositionalEncoding::new(10, 4);
        let y = s.forward(&Var::constant(Tensor::zeros(&[1, 3, 4])));
        assert_eq!(*y.value(), sinusoid_table(3, 4).reshape(&[1, 3, 4]));
        assert_eq!(
            s.rows(&[2]).value().data(),
            &sinusoid_table(3, 4).data()[8..12]
        );
    }
}
