//! Dropout with a counter-based random stream: element `i` of a call with seed `s` is kept
//! when the 16-bit draw `u(s, i)` is at least `p·2¹⁶`, and kept values are scaled by
//! `1/(1-p)`.
//!
//! The draw depends only on `(s, i)` ([`CounterRng`]), never on which thread computed it,
//! so the mask is the same for 1 or 2 threads. One 64-bit hash yields the draws of four
//! consecutive elements, a quarter of the hashing of one draw per element. The keep mask is
//! saved as one byte per element for the backward, which multiplies by the same mask.
//! `p = 0` (and evaluation, where callers skip the op) is the identity.

use rayon::prelude::*;

use crate::autograd::tape::Var;
use crate::tensor::{CounterRng, Tensor};

/// Elements per parallel task (a multiple of 4, so tasks never split one hash).
const CHUNK: usize = 1 << 14;

/// Writes the keep flags (1 = kept) of elements `start..start + out.len()` of the stream
/// `seed` for probability `p` into `out`. Element `e` uses 16 bits of hash `e / 4`.
pub fn fill_keep_mask(out: &mut [u8], start: usize, p: f32, seed: u64) {
    assert!((0.0..1.0).contains(&p), "dropout: p = {p} is not in [0, 1)");
    let rng = CounterRng::new(seed);
    let threshold = (p as f64 * 65536.0).round() as u32;
    let mut e = start;
    let mut i = 0;
    // Whole hashes first once aligned: four flags per hash, no per-lane bookkeeping.
    if e.is_multiple_of(4) {
        let whole = out.len() / 4 * 4;
        for (j, quad) in out[..whole].chunks_exact_mut(4).enumerate() {
            let bits = rng.bits((e / 4 + j) as u64);
            for (l, m) in quad.iter_mut().enumerate() {
                *m = (((bits >> (16 * l)) & 0xFFFF) as u32 >= threshold) as u8;
            }
        }
        e += whole;
        i += whole;
    }
    while i < out.len() {
        let bits = rng.bits((e / 4) as u64);
        let lanes = (4 - e % 4).min(out.len() - i);
        for l in 0..lanes {
            let draw = ((bits >> (16 * ((e + l) % 4))) & 0xFFFF) as u32;
            out[i + l] = (draw >= threshold) as u8;
        }
        e += lanes;
        i += lanes;
    }
}

/// The keep mask (1 = kept) of `n` elements for probability `p` and `seed`.
pub fn dropout_mask(n: usize, p: f32, seed: u64) -> Vec<u8> {
    let mut mask = vec![0u8; n];
    if n < CHUNK {
        fill_keep_mask(&mut mask, 0, p, seed);
    } else {
        mask.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(t, out)| fill_keep_mask(out, t * CHUNK, p, seed));
    }
    mask
}

pub(crate) fn apply(x: &mut [f32], mask: &[u8], scale: f32) {
    for (v, &m) in x.iter_mut().zip(mask) {
        *v *= if m != 0 { scale } else { 0.0 };
    }
}

/// [`apply`] over a whole tensor, in parallel when large.
fn apply_par(x: &mut [f32], mask: &[u8], scale: f32) {
    super::par_chunks(x, |off, c| {
        let n = c.len();
        apply(c, &mask[off..off + n], scale)
    });
}

impl Var {
    /// Dropout with probability `p` and stream `seed` (use a fresh seed per call and step).
    pub fn dropout(&self, p: f32, seed: u64) -> Var {
        if p == 0.0 {
            return self.clone();
        }
        let mask = dropout_mask(self.numel(), p, seed);
        let scale = 1.0 / (1.0 - p);
        let mut y: Tensor = (*self.value()).clone();
        apply_par(y.data_mut(), &mask, scale);
        Var::from_op(y, &[self], move |mut g| {
            apply_par(g.data_mut(), &mask, scale);
            vec![Some(g)]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::dropout_mask;
    use crate::autograd::gradcheck::assert_gradients;
    use crate::autograd::Var;
    use crate::tensor::Tensor;

    #[test]
    fn dropout_gradient_rate_and_determinism() {
        let x = Tensor::randn(&[4, 9], 1);
        assert_gradients("dropout", |v| v[0].dropout(0.3, 7), &[&x]);
        let n = 100_000;
        let m = dropout_mask(n, 0.1, 3);
        let kept = m.iter().map(|&b| b as usize).sum::<usize>() as f64 / n as f64;
        assert!((kept - 0.9).abs() < 0.005, "kept fraction {kept}");
        assert_eq!(m, dropout_mask(n, 0.1, 3), "same seed, same mask");
        assert_ne!(m, dropout_mask(n, 0.1, 4), "another seed, another mask");
        // A prefix of a longer call is the same mask (position, not length, decides).
        assert_eq!(dropout_mask(1000, 0.1, 3)[..], m[..1000]);
        // Any window of the stream, at any alignment, matches the whole.
        let mut w = vec![0u8; 37];
        super::fill_keep_mask(&mut w, 50_001, 0.1, 3);
        assert_eq!(w[..], m[50_001..50_038]);
        let v = Var::constant(Tensor::ones(&[8]));
        let y = v.dropout(0.5, 1);
        assert!(y.value().data().iter().all(|&e| e == 0.0 || e == 2.0));
        assert_eq!(v.dropout(0.0, 1).id(), v.id(), "p = 0 is the identity");
    }
}
