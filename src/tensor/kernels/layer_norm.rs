//! Layer normalisation over rows and its backward maths (the LayerNorm of every
//! transformer block in the VAE and the denoiser, and the normalisation inside
//! AdaLN before its modulation).
//!
//! Forward, for one row `x` of `C` values:
//! `μ = Σx/C`, `σ² = Σ(x-μ)²/C` (biased, as PyTorch), `r = 1/√(σ²+ε)`,
//! `x̂ = (x-μ)·r`, `y = γ ⊙ x̂ + β`. The variance is taken in two passes (mean
//! first, then squared deviations), which stays accurate when `|μ| ≫ σ`.
//!
//! Backward, with `g = γ ⊙ dy`:
//! `dx = r · (g - mean(g) - x̂ · mean(g ⊙ x̂))`, `dγ = Σ_rows dy ⊙ x̂`, `dβ = Σ_rows dy`.

use super::{dot_lanes, for_each_row, rows_per_task, sum_lanes, PARALLEL_MIN_ELEMS};
use crate::tensor::Tensor;
use rayon::prelude::*;

/// Rows summed together into one partial `dγ`/`dβ` before the partials are
/// added in order. Fixed (not derived from the thread count) so the bits of
/// `dγ`/`dβ` never depend on how many threads ran.
const GRAD_BLOCK_ROWS: usize = 64;

/// Normalises one row into `y`; returns `(μ, r)`.
#[inline]
fn norm_row(
    x: &[f32],
    gamma: Option<&[f32]>,
    beta: Option<&[f32]>,
    eps: f32,
    y: &mut [f32],
) -> (f32, f32) {
    let c = x.len() as f32;
    let mu = sum_lanes(x) / c;
    for (o, &v) in y.iter_mut().zip(x) {
        *o = v - mu;
    }
    let var = dot_lanes(y, y) / c;
    let r = 1.0 / (var + eps).sqrt();
    match (gamma, beta) {
        (Some(g), Some(b)) => {
            for ((o, &gv), &bv) in y.iter_mut().zip(g).zip(b) {
                *o = *o * r * gv + bv;
            }
        }
        (Some(g), None) => {
            for (o, &gv) in y.iter_mut().zip(g) {
                *o = *o * r * gv;
            }
        }
        (None, Some(b)) => {
            for (o, &bv) in y.iter_mut().zip(b) {
                *o = *o * r + bv;
            }
        }
        (None, None) => {
            for o in y.iter_mut() {
                *o *= r;
            }
        }
    }
    (mu, r)
}

fn check_params(op: &str, gamma: Option<&[f32]>, beta: Option<&[f32]>, c: usize) {
    for (name, p) in [("gamma", gamma), ("beta", beta)] {
        if let Some(p) = p {
            assert_eq!(
                p.len(),
                c,
                "{op}: {name} has {} values, rows have {c}",
                p.len()
            );
        }
    }
}

/// Layer norm of each row of `x` (`[R, C]`) into `out` (`[R, C]`); writes the
/// per-row mean into `mean` (`[R]`) and `1/√(σ²+ε)` into `rstd` (`[R]`).
/// `gamma`/`beta` (each `[C]`) default to ones/zeros when absent.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_rows(
    x: &[f32],
    gamma: Option<&[f32]>,
    beta: Option<&[f32]>,
    eps: f32,
    out: &mut [f32],
    mean: &mut [f32],
    rstd: &mut [f32],
    c: usize,
) {
    let op = "layer_norm_rows";
    assert!(
        c > 0 && x.len() == out.len() && x.len().is_multiple_of(c),
        "{op}: input of {} values, output of {}, rows of {c}",
        x.len(),
        out.len()
    );
    let rows = x.len() / c;
    assert!(
        mean.len() == rows && rstd.len() == rows,
        "{op}: {rows} rows but mean holds {} and rstd {}",
        mean.len(),
        rstd.len()
    );
    check_params(op, gamma, beta, c);
    let per = if x.len() < PARALLEL_MIN_ELEMS {
        rows.max(1)
    } else {
        rows_per_task(c)
    };
    let task = |t: usize, ((ys, ms), rs): ((&mut [f32], &mut [f32]), &mut [f32])| {
        for (j, y) in ys.chunks_mut(c).enumerate() {
            let r0 = (t * per + j) * c;
            let (mu, r) = norm_row(&x[r0..r0 + c], gamma, beta, eps, y);
            ms[j] = mu;
            rs[j] = r;
        }
    };
    if x.len() < PARALLEL_MIN_ELEMS {
        task(0, ((out, mean), rstd));
    } else {
        out.par_chunks_mut(per * c)
            .zip(mean.par_chunks_mut(per))
            .zip(rstd.par_chunks_mut(per))
            .enumerate()
            .for_each(|(t, parts)| task(t, parts));
    }
}

/// Layer norm backward. Inputs: `x` and `dy` (`[R, C]`), `gamma` (`[C]` or
/// absent), and the `mean`/`rstd` (`[R]`) the forward returned. Writes `dx`
/// (`[R, C]`) and, when asked, `dgamma` and `dbeta` (`[C]`), all overwritten.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_backward_rows(
    x: &[f32],
    gamma: Option<&[f32]>,
    mean: &[f32],
    rstd: &[f32],
    dy: &[f32],
    dx: &mut [f32],
    dgamma: Option<&mut [f32]>,
    dbeta: Option<&mut [f32]>,
    c: usize,
) {
    let op = "layer_norm_backward_rows";
    assert!(
        c > 0 && x.len() == dx.len() && x.len() == dy.len() && x.len().is_multiple_of(c),
        "{op}: x of {} values, dy of {}, dx of {}, rows of {c}",
        x.len(),
        dy.len(),
        dx.len()
    );
    let rows = x.len() / c;
    assert!(
        mean.len() == rows && rstd.len() == rows,
        "{op}: {rows} rows but mean holds {} and rstd {}",
        mean.len(),
        rstd.len()
    );
    check_params(op, gamma, None, c);
    for_each_row(dx, c, |r, g| {
        let (xr, dr) = (&x[r * c..(r + 1) * c], &dy[r * c..(r + 1) * c]);
        let (mu, rs) = (mean[r], rstd[r]);
        // g holds γ⊙dy for now; x̂ is recomputed on the fly (cheaper than storing it).
        match gamma {
            Some(gm) => {
                for ((o, &d), &gv) in g.iter_mut().zip(dr).zip(gm) {
                    *o = d * gv;
                }
            }
            None => g.copy_from_slice(dr),
        }
        let mut acc_g = [0.0f32; 8];
        let mut acc_gx = [0.0f32; 8];
        for (j, (&gv, &xv)) in g.iter().zip(xr).enumerate() {
            acc_g[j % 8] += gv;
            acc_gx[j % 8] += gv * (xv - mu) * rs;
        }
        let fold = |a: [f32; 8]| ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]));
        let inv_c = 1.0 / c as f32;
        let mg = fold(acc_g) * inv_c;
        let mgx = fold(acc_gx) * inv_c;
        for (o, &xv) in g.iter_mut().zip(xr) {
            let xh = (xv - mu) * rs;
            *o = rs * (*o - mg - xh * mgx);
        }
    });
    if dgamma.is_none() && dbeta.is_none() {
        return;
    }
    // Partial sums over fixed blocks of rows, then the blocks in order.
    let blocks = rows.div_ceil(GRAD_BLOCK_ROWS);
    let mut partial = vec![0.0f32; blocks * 2 * c];
    let block = |b: usize, p: &mut [f32]| {
        let (pg, pb) = p.split_at_mut(c);
        for r in b * GRAD_BLOCK_ROWS..((b + 1) * GRAD_BLOCK_ROWS).min(rows) {
            let (xr, dr) = (&x[r * c..(r + 1) * c], &dy[r * c..(r + 1) * c]);
            let (mu, rs) = (mean[r], rstd[r]);
            for (((a, bb), &xv), &d) in pg.iter_mut().zip(pb.iter_mut()).zip(xr).zip(dr) {
                *a += d * (xv - mu) * rs;
                *bb += d;
            }
        }
    };
    if x.len() < PARALLEL_MIN_ELEMS {
        for (b, p) in partial.chunks_mut(2 * c).enumerate() {
            block(b, p);
        }
    } else {
        partial
            .par_chunks_mut(2 * c)
            .enumerate()
            .for_each(|(b, p)| block(b, p));
    }
    let mut sg = vec![0.0f32; c];
    let mut sb = vec![0.0f32; c];
    for p in partial.chunks(2 * c) {
        for j in 0..c {
            sg[j] += p[j];
            sb[j] += p[c + j];
        }
    }
    if let Some(dg) = dgamma {
        assert_eq!(
            dg.len(),
            c,
            "{op}: dgamma has {} values, rows have {c}",
            dg.len()
        );
        dg.copy_from_slice(&sg);
    }
    if let Some(db) = dbeta {
        assert_eq!(
            db.len(),
            c,
            "{op}: dbeta has {} values, rows have {c}",
            db.len()
        );
        db.copy_from_slice(&sb);
    }
}

/// Gradients of a layer norm, from [`layer_norm_backward`].
#[derive(Clone, Debug)]
pub struct LayerNormGrads {
    /// Gradient for the input, same shape as `x`.
    pub dx: Tensor,
    /// Gradient for `gamma` (`[C]`).
    pub dgamma: Vec<f32>,
    /// Gradient for `beta` (`[C]`).
    pub dbeta: Vec<f32>,
}

/// Tensor-level layer norm backward over the last axis: `x`, `dy` are `[.., C]`,
/// `mean`/`rstd` come from [`super::layer_norm_with_stats`].
pub fn layer_norm_backward(
    x: &Tensor,
    gamma: Option<&[f32]>,
    mean: &[f32],
    rstd: &[f32],
    dy: &Tensor,
) -> LayerNormGrads {
    assert!(
        x.rank() >= 1 && x.shape() == dy.shape(),
        "layer_norm_backward: shapes {:?} and {:?} differ",
        x.shape(),
        dy.shape()
    );
    let c = x.shape()[x.rank() - 1];
    let mut dx = Tensor::zeros(x.shape());
    let mut dgamma = vec![0.0; c];
    let mut dbeta = vec![0.0; c];
    layer_norm_backward_rows(
        x.data(),
        gamma,
        mean,
        rstd,
        dy.data(),
        dx.data_mut(),
        Some(&mut dgamma),
        Some(&mut dbeta),
        c,
    );
    LayerNormGrads { dx, dgamma, dbeta }
}

/// Reference: layer norm of one row in `f64`, the textbook way.
pub fn layer_norm_naive(x: &[f64], gamma: &[f64], beta: &[f64], eps: f64) -> Vec<f64> {
    let c = x.len() as f64;
    let mu = x.iter().sum::<f64>() / c;
    let var = x.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / c;
    let r = 1.0 / (var + eps).sqrt();
    (0..x.len())
        .map(|j| (x[j] - mu) * r * gamma[j] + beta[j])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::check::{assert_close, finite_diff};
    use super::*;
    use crate::tensor::SeededRng;

    fn to64(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&x| x as f64).collect()
    }

    #[test]
    fn fast_matches_naive_on_odd_shapes() {
        let mut rng = SeededRng::new(21);
        for &(rows, c) in &[(1, 1), (4, 7), (3, 33), (2, 129), (400, 129)] {
            // An offset mean checks the two-pass variance.
            let x: Vec<f32> = rng
                .normal_vec(rows * c)
                .iter()
                .map(|v| 3.0 * v + 5.0)
                .collect();
            let g = rng.normal_vec(c);
            let b = rng.normal_vec(c);
            let mut y = vec![0.0; rows * c];
            let (mut mu, mut rs) = (vec![0.0; rows], vec![0.0; rows]);
            layer_norm_rows(&x, Some(&g), Some(&b), 1e-5, &mut y, &mut mu, &mut rs, c);
            let want: Vec<f64> = x
                .chunks(c)
                .flat_map(|row| layer_norm_naive(&to64(row), &to64(&g), &to64(&b), 1e-5))
                .collect();
            assert_close(&y, &want, 2e-5, 2e-5, &format!("{rows}x{c}"));
            let want_mu: Vec<f64> = x
                .chunks(c)
                .map(|row| to64(row).iter().sum::<f64>() / c as f64)
                .collect();
            assert_close(&mu, &want_mu, 1e-5, 1e-5, "mean");
            // Without gamma/beta it is the plain normalisation.
            let ones = vec![1.0; c];
            let zeros = vec![0.0; c];
            layer_norm_rows(&x, None, None, 1e-5, &mut y, &mut mu, &mut rs, c);
            let want: Vec<f64> = x
                .chunks(c)
                .flat_map(|row| layer_norm_naive(&to64(row), &ones, &zeros, 1e-5))
                .collect();
            assert_close(&y, &want, 2e-5, 2e-5, &format!("{rows}x{c} plain"));
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = SeededRng::new(22);
        for &(rows, c) in &[(3usize, 7usize), (2, 33), (70, 5)] {
            let x = rng.normal_vec(rows * c);
            let dy = rng.normal_vec(rows * c);
            let g = rng.normal_vec(c);
            let b = rng.normal_vec(c);
            let mut y = vec![0.0; rows * c];
            let (mut mu, mut rs) = (vec![0.0; rows], vec![0.0; rows]);
            layer_norm_rows(&x, Some(&g), Some(&b), 1e-5, &mut y, &mut mu, &mut rs, c);
            let mut dx = vec![0.0; rows * c];
            let (mut dg, mut db) = (vec![0.0; c], vec![0.0; c]);
            layer_norm_backward_rows(
                &x,
                Some(&g),
                &mu,
                &rs,
                &dy,
                &mut dx,
                Some(&mut dg),
                Some(&mut db),
                c,
            );
            let (g64, b64) = (to64(&g), to64(&b));
            let want_dx = finite_diff(&x, &dy, |xs| {
                xs.chunks(c)
                    .flat_map(|row| layer_norm_naive(row, &g64, &b64, 1e-5))
                    .collect()
            });
            assert_close(&dx, &want_dx, 1e-4, 1e-4, &format!("dx {rows}x{c}"));
            // dγ: differentiate with respect to γ, rows held fixed.
            let x64 = to64(&x);
            let want_dg = finite_diff(&g, &vec![1.0; c], |gs| {
                let mut s = vec![0.0; c];
                for (row, d) in x64.chunks(c).zip(dy.chunks(c)) {
                    let y = layer_norm_naive(row, gs, &b64, 1e-5);
                    for j in 0..c {
                        s[j] += y[j] * d[j] as f64;
                    }
                }
                s
            });
            assert_close(&dg, &want_dg, 1e-4, 1e-4, "dgamma");
            let want_db: Vec<f64> = (0..c)
                .map(|j| dy.chunks(c).map(|d| d[j] as f64).sum())
                .collect();
            assert_close(&db, &want_db, 1e-4, 1e-5, "dbeta");
        }
    }

    #[test]
    fn gradients_are_bitwise_identical_across_thread_counts() {
        let (rows, c) = (700, 96);
        let mut rng = SeededRng::new(23);
        let x = rng.normal_vec(rows * c);
        let dy = rng.normal_vec(rows * c);
        let g = rng.normal_vec(c);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let t = Tensor::from_slice(&x, &[rows, c]);
                let (y, mu, rs) = super::super::layer_norm_with_stats(&t, Some(&g), None, 1e-5);
                let gr = layer_norm_backward(
                    &t,
                    Some(&g),
                    &mu,
                    &rs,
                    &Tensor::from_slice(&dy, &[rows, c]),
                );
                let mut bits: Vec<u32> = y.data().iter().map(|v| v.to_bits()).collect();
                bits.extend(gr.dx.data().iter().map(|v| v.to_bits()));
                bits.extend(gr.dgamma.iter().chain(&gr.dbeta).map(|v| v.to_bits()));
                bits
            })
        };
        let one = run(1);
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
    }

    #[test]
    #[should_panic(expected = "layer_norm_rows: gamma has 3 values, rows have 4")]
    fn wrong_gamma_length_names_op() {
        let (mut y, mut m, mut r) = (vec![0.0; 8], vec![0.0; 2], vec![0.0; 2]);
        layer_norm_rows(
            &[0.0; 8],
            Some(&[1.0; 3]),
            None,
            1e-5,
            &mut y,
            &mut m,
            &mut r,
            4,
        );
    }
}
