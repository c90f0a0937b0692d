//! Softmax and log-softmax over rows, with an optional additive mask, and their
//! backward maths. Attention (the paper's self- and cross-attention blocks)
//! applies these to scores `[B, heads, Tq, Tk]` read as rows of `Tk` values.
//!
//! Forward, for one row `x` (`C` values) and mask row `m`:
//! `z = x + m`, `y_j = exp(z_j - max z) / Σ_i exp(z_i - max z)`.
//! Subtracting the maximum keeps every exponent ≤ 0, so nothing overflows.
//! A row whose `z` is `-inf` everywhere (every key hidden) has no defined
//! softmax; we return zeros there (log-softmax: `-inf`), so the caller sees an
//! empty attention instead of NaNs spreading through the network.
//!
//! Backward: softmax `dx = y ⊙ (dy - Σ_j dy_j y_j)`; log-softmax
//! `dx = dy - exp(y) · Σ_j dy_j`. The mask is a constant and gets no gradient.

use super::{dot_lanes, exp, for_each_row, sum_lanes};

/// Checks the lengths shared by the row kernels and returns the number of mask rows.
fn check(op: &str, x: &[f32], mask: Option<&[f32]>, out: &[f32], c: usize) -> usize {
    assert!(
        c > 0 && x.len() == out.len() && x.len().is_multiple_of(c),
        "{op}: input of {} values, output of {}, rows of {c}",
        x.len(),
        out.len()
    );
    match mask {
        None => 0,
        Some(m) => {
            let mr = m.len() / c.max(1);
            assert!(
                !m.is_empty() && m.len() == mr * c && (x.len() / c).is_multiple_of(mr),
                "{op}: mask of {} values does not repeat over {} rows of {c}",
                m.len(),
                x.len() / c
            );
            mr
        }
    }
}

/// Writes `z = x + mask_row` into `out` and returns `max z`.
#[inline]
fn masked_into(x: &[f32], mask: Option<&[f32]>, out: &mut [f32]) -> f32 {
    let mut mx = f32::NEG_INFINITY;
    match mask {
        Some(m) => {
            for ((o, &v), &mv) in out.iter_mut().zip(x).zip(m) {
                *o = v + mv;
                mx = mx.max(*o);
            }
        }
        None => {
            for (o, &v) in out.iter_mut().zip(x) {
                *o = v;
                mx = mx.max(v);
            }
        }
    }
    mx
}

fn mask_row(mask: Option<&[f32]>, mr: usize, r: usize, c: usize) -> Option<&[f32]> {
    mask.map(|m| {
        let i = r % mr;
        &m[i * c..(i + 1) * c]
    })
}

/// Softmax of each row of `x` (`[R, C]`, plus `mask`) into `out` (`[R, C]`).
///
/// `mask`, when given, holds `Rm·C` additive values and row `r` uses mask row
/// `r % Rm`: a `[Tq, Tk]` mask repeats over the `[B, heads]` of the scores.
pub fn softmax_rows(x: &[f32], mask: Option<&[f32]>, out: &mut [f32], c: usize) {
    let mr = check("softmax_rows", x, mask, out, c);
    for_each_row(out, c, |r, y| {
        let mx = masked_into(&x[r * c..(r + 1) * c], mask_row(mask, mr, r, c), y);
        if mx == f32::NEG_INFINITY {
            y.fill(0.0);
            return;
        }
        for v in y.iter_mut() {
            *v = exp(*v - mx);
        }
        let inv = 1.0 / sum_lanes(y);
        for v in y.iter_mut() {
            *v *= inv;
        }
    });
}

/// Log-softmax of each row of `x` (`[R, C]`, plus `mask` as in [`softmax_rows`]).
pub fn log_softmax_rows(x: &[f32], mask: Option<&[f32]>, out: &mut [f32], c: usize) {
    let mr = check("log_softmax_rows", x, mask, out, c);
    for_each_row(out, c, |r, y| {
        let mx = masked_into(&x[r * c..(r + 1) * c], mask_row(mask, mr, r, c), y);
        if mx == f32::NEG_INFINITY {
            y.fill(f32::NEG_INFINITY);
            return;
        }
        // Sum the exponentials with the same lane scheme as softmax; the row
        // itself keeps the shifted logits.
        let mut acc = [0.0f32; 8];
        let mut chunks = y.chunks_exact(8);
        for ch in &mut chunks {
            for l in 0..8 {
                acc[l] += exp(ch[l] - mx);
            }
        }
        let tail: f32 = chunks.remainder().iter().map(|&v| exp(v - mx)).sum();
        let s = ((acc[0] + acc[4]) + (acc[1] + acc[5]))
            + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
            + tail;
        let shift = mx + s.ln();
        for v in y.iter_mut() {
            *v -= shift;
        }
    });
}

/// Softmax backward: `dx = y ⊙ (dy - ⟨dy, y⟩)` row by row (`[R, C]` each).
pub fn softmax_backward_rows(y: &[f32], dy: &[f32], dx: &mut [f32], c: usize) {
    check("softmax_backward_rows", y, None, dx, c);
    assert_eq!(
        y.len(),
        dy.len(),
        "softmax_backward_rows: y and dy differ in length"
    );
    for_each_row(dx, c, |r, g| {
        let (yr, dr) = (&y[r * c..(r + 1) * c], &dy[r * c..(r + 1) * c]);
        let s = dot_lanes(yr, dr);
        for ((o, &yv), &dv) in g.iter_mut().zip(yr).zip(dr) {
            *o = yv * (dv - s);
        }
    });
}

/// Log-softmax backward: `dx = dy - exp(y) · Σ dy` row by row (`[R, C]` each).
pub fn log_softmax_backward_rows(y: &[f32], dy: &[f32], dx: &mut [f32], c: usize) {
    check("log_softmax_backward_rows", y, None, dx, c);
    assert_eq!(
        y.len(),
        dy.len(),
        "log_softmax_backward_rows: y and dy differ in length"
    );
    for_each_row(dx, c, |r, g| {
        let (yr, dr) = (&y[r * c..(r + 1) * c], &dy[r * c..(r + 1) * c]);
        let s = sum_lanes(dr);
        for ((o, &yv), &dv) in g.iter_mut().zip(yr).zip(dr) {
            *o = dv - exp(yv) * s;
        }
    });
}

/// Reference: softmax (or log-softmax) of one row in `f64`, the textbook way.
pub fn softmax_naive(z: &[f64], log: bool) -> Vec<f64> {
    let mx = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if mx == f64::NEG_INFINITY {
        return vec![if log { f64::NEG_INFINITY } else { 0.0 }; z.len()];
    }
    let s: f64 = z.iter().map(|&v| (v - mx).exp()).sum();
    z.iter()
        .map(|&v| {
            if log {
                v - mx - s.ln()
            } else {
                (v - mx).exp() / s
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::check::{assert_close, finite_diff};
    use super::*;
    use crate::tensor::SeededRng;

    fn rows_naive(x: &[f32], mask: Option<&[f32]>, c: usize, log: bool) -> Vec<f64> {
        let mr = mask.map_or(1, |m| m.len() / c);
        x.chunks(c)
            .enumerate()
            .flat_map(|(r, row)| {
                let z: Vec<f64> = (0..c)
                    .map(|j| row[j] as f64 + mask.map_or(0.0, |m| m[(r % mr) * c + j] as f64))
                    .collect();
                softmax_naive(&z, log)
            })
            .collect()
    }

    #[test]
    fn fast_matches_naive_on_odd_shapes_with_and_without_mask() {
        let mut rng = SeededRng::new(11);
        // 300 rows of 129 exceed PARALLEL_MIN_ELEMS, so the parallel path runs too.
        for &(rows, c) in &[(1, 1), (3, 7), (5, 33), (2, 129), (300, 129)] {
            let x: Vec<f32> = rng.normal_vec(rows * c).iter().map(|v| v * 4.0).collect();
            let mut mask = vec![0.0f32; c];
            mask[c / 2] = f32::NEG_INFINITY;
            for m in [None, Some(&mask[..])] {
                for log in [false, true] {
                    let mut out = vec![0.0; rows * c];
                    if log {
                        log_softmax_rows(&x, m, &mut out, c);
                    } else {
                        softmax_rows(&x, m, &mut out, c);
                    }
                    let want = rows_naive(&x, m, c, log);
                    if c == 1 && m.is_some() {
                        continue; // Every entry is hidden: covered by the next test.
                    }
                    assert_close(&out, &want, 1e-6, 1e-5, &format!("{rows}x{c} log={log}"));
                }
            }
        }
    }

    #[test]
    fn fully_masked_row_gives_zeros_not_nan() {
        let x = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        let ninf = f32::NEG_INFINITY;
        let mask = [ninf, ninf, ninf, 0.0, ninf, 0.0];
        let mut y = [9.0f32; 6];
        softmax_rows(&x, Some(&mask), &mut y, 3);
        assert_eq!(&y[..3], &[0.0, 0.0, 0.0]);
        assert!((y[3] + y[5] - 1.0).abs() < 1e-6 && y[4] == 0.0);
        let mut dx = [9.0f32; 6];
        softmax_backward_rows(&y, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &mut dx, 3);
        assert!(dx.iter().all(|v| v.is_finite()));
        assert_eq!(&dx[..3], &[0.0, 0.0, 0.0]);
        let mut ly = [0.0f32; 6];
        log_softmax_rows(&x, Some(&mask), &mut ly, 3);
        assert!(ly[..3].iter().all(|&v| v == ninf));
        assert!((ly[3].exp() + ly[5].exp() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = SeededRng::new(12);
        for &c in &[1usize, 7, 33] {
            let rows = 3;
            let x = rng.normal_vec(rows * c);
            let dy = rng.normal_vec(rows * c);
            let mut mask = vec![0.0f32; c];
            mask[0] = -20.0; // a finite mask (a huge one would swamp the f64 differences)
            for log in [false, true] {
                let mut y = vec![0.0; rows * c];
                let mut dx = vec![0.0; rows * c];
                if log {
                    log_softmax_rows(&x, Some(&mask), &mut y, c);
                    log_softmax_backward_rows(&y, &dy, &mut dx, c);
                } else {
                    softmax_rows(&x, Some(&mask), &mut y, c);
                    softmax_backward_rows(&y, &dy, &mut dx, c);
                }
                let mask64: Vec<f64> = mask.iter().map(|&v| v as f64).collect();
                let want = finite_diff(&x, &dy, |xs| {
                    xs.chunks(c)
                        .flat_map(|row| {
                            let z: Vec<f64> = row.iter().zip(&mask64).map(|(a, b)| a + b).collect();
                            softmax_naive(&z, log)
                        })
                        .collect()
                });
                assert_close(&dx, &want, 1e-5, 1e-4, &format!("c={c} log={log}"));
            }
        }
    }

    #[test]
    fn parallel_rows_are_bitwise_identical_across_thread_counts() {
        let c = 65;
        let x = SeededRng::new(13).normal_vec(1000 * c);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut y = vec![0.0; x.len()];
            pool.install(|| softmax_rows(&x, None, &mut y, c));
            y.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(run(1), run(2));
        assert_eq!(run(1), run(3));
    }

    #[test]
    #[should_panic(expected = "softmax_rows: mask of 6 values does not repeat over 3 rows of 3")]
    fn mask_length_mismatch_panics_with_op_name() {
        let mut y3 = [0.0; 9];
        softmax_rows(&[0.0; 9], Some(&[0.0; 6][..]), &mut y3, 3);
    }
}
