//! Random numbers whose bits are fixed by the seed.
//!
//! [`SeededRng`] is a sequential generator (xoshiro256++) for initialisation,
//! data sampling and diffusion noise. Its whole state is four `u64`s, so a
//! training checkpoint can store it and a resumed run continues bit for bit.
//!
//! [`CounterRng`] is stateless: the value at position `i` of stream `seed` is a
//! hash of `(seed, i)`. Dropout uses it, so the mask of element `i` does not
//! depend on which thread computed it or in what order.

use rand::RngCore;

/// SplitMix64 step: the standard way to expand a seed into well-mixed words.
fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seeded xoshiro256++ generator.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SeededRng {
    s: [u64; 4],
}

impl SeededRng {
    /// A generator whose stream is fixed by `seed`.
    pub fn new(seed: u64) -> SeededRng {
        let mut x = seed;
        SeededRng {
            s: [
                splitmix64(&mut x),
                splitmix64(&mut x),
                splitmix64(&mut x),
                splitmix64(&mut x),
            ],
        }
    }

    /// The full state, for checkpoints.
    pub fn state(&self) -> [u64; 4] {
        self.s
    }

    /// Restores a state saved by [`SeededRng::state`].
    pub fn from_state(s: [u64; 4]) -> SeededRng {
        SeededRng { s }
    }

    /// Next 64 random bits.
    pub fn next_u64_raw(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)` with 24 random bits (every value exactly representable).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64_raw() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// Uniform integer in `[0, n)`. Panics if `n == 0`.
    pub fn below(&mut self, n: usize) -> usize {
        assert!(n > 0, "SeededRng::below: empty range");
        // Lemire's multiply-shift; the tiny bias for huge n is irrelevant here.
        ((self.next_u64_raw() as u128 * n as u128) >> 64) as usize
    }

    /// A standard-normal sample (Box–Muller in f64, one value per call).
    pub fn normal(&mut self) -> f32 {
        let u1 = ((self.next_u64_raw() >> 11) as f64 + 1.0) * (1.0 / (1u64 << 53) as f64);
        let u2 = (self.next_u64_raw() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }

    /// `n` standard-normal samples.
    pub fn normal_vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.normal()).collect()
    }

    /// `n` uniform samples in `[lo, hi)`.
    pub fn uniform_vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| lo + (hi - lo) * self.uniform()).collect()
    }

    /// Fisher–Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

impl RngCore for SeededRng {
    fn next_u32(&mut self) -> u32 {
        (self.next_u64_raw() >> 32) as u32
    }
    fn next_u64(&mut self) -> u64 {
        self.next_u64_raw()
    }
    fn fill_bytes(&mut self, dest: &mut [u8]) {
        for chunk in dest.chunks_mut(8) {
            let v = self.next_u64_raw().to_le_bytes();
            chunk.copy_from_slice(&v[..chunk.len()]);
        }
    }
    fn try_fill_bytes(&mut self, dest: &mut [u8]) -> Result<(), rand::Error> {
        self.fill_bytes(dest);
        Ok(())
    }
}

/// A counter-based generator: `uniform(i)` depends only on `(seed, i)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CounterRng {
    seed: u64,
}

impl CounterRng {
    /// The stream named by `seed`.
    pub fn new(seed: u64) -> CounterRng {
        let mut x = seed;
        CounterRng {
            seed: splitmix64(&mut x),
        }
    }

    /// 64 random bits at position `i`.
    pub fn bits(&self, i: u64) -> u64 {
        let mut x = self.seed ^ i.wrapping_mul(0xD1B5_4A32_D192_ED03);
        splitmix64(&mut x)
    }

    /// Uniform in `[0, 1)` at position `i`.
    pub fn uniform(&self, i: u64) -> f32 {
        (self.bits(i) >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_state_round_trips() {
        let mut a = SeededRng::new(42);
        let mut b = SeededRng::new(42);
        let _ = a.normal_vec(10);
        let _ = b.normal_vec(10);
        let saved = a.state();
        let x = a.normal_vec(5);
        let mut c = SeededRng::from_state(saved);
        assert_eq!(x, c.normal_vec(5));
        assert_eq!(x, b.normal_vec(5));
        assert_ne!(SeededRng::new(1).uniform(), SeededRng::new(2).uniform());
    }

    #[test]
    fn normal_and_uniform_have_the_right_moments() {
        let mut r = SeededRng::new(7);
        let n = 200_000;
        let v = r.normal_vec(n);
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 0.01 && (var - 1.0).abs() < 0.02,
            "{mean} {var}"
        );
        let c = CounterRng::new(3);
        let m = (0..n as u64).map(|i| c.uniform(i) as f64).sum::<f64>() / n as f64;
        assert!((m - 0.5).abs() < 0.005, "{m}");
    }
}
