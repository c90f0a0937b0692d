//! Batched GEMM: many independent products `C_i = op(A_i)·op(B_i)`, as in
//! attention's per-head `Q·Kᵀ` and `P·V` (`[B·heads, T, dh]` operands).

use super::{gemm_with, Split, Transpose};
use rayon::prelude::*;

/// `batch` independent products `C_i = op(A_i)·op(B_i)` (or `+=`), with
/// `A_i = a[i·a_step..]`, `B_i = b[i·b_step..]` (`b_step = 0` shares one B, as a
/// Linear weight) and `C_i = c[i·M·N..]`; layouts per entry as in [`gemm`].
///
/// When each product is small (attention's `[T, dh]·[dh, T]` per head) the
/// entries themselves are spread over the pool, one single-threaded kernel
/// call each; otherwise the entries run in order and each is split as in
/// [`gemm`]. Either way every element is computed by one call, so the bits do
/// not depend on the thread count.
#[allow(clippy::too_many_arguments)]
pub fn gemm_batched(
    batch: usize,
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    a_step: usize,
    ta: Transpose,
    b: &[f32],
    b_step: usize,
    tb: Transpose,
    c: &mut [f32],
    accumulate: bool,
) {
    if batch == 0 || m == 0 || n == 0 {
        return;
    }
    let last = batch - 1;
    assert!(
        a.len() >= last * a_step + m * k
            && b.len() >= last * b_step + k * n
            && c.len() >= batch * m * n,
        "gemm_batched: buffers too short for {batch} x (M={m} K={k} N={n}): a {}, b {}, c {}",
        a.len(),
        b.len(),
        c.len()
    );
    let threads = rayon::current_num_threads();
    let macs = m * n * k;
    let one = Split {
        min_macs: usize::MAX,
        ..Split::DEFAULT
    };
    // Spread entries when a single entry would not be split anyway, or when
    // there are enough entries to keep every thread busy on its own.
    let per_entry = threads > 1 && (macs < Split::DEFAULT.min_macs || batch >= 2 * threads);
    let entry = |i: usize, ci: &mut [f32], s: &Split| {
        gemm_with(
            s,
            m,
            k,
            n,
            &a[i * a_step..],
            ta,
            &b[i * b_step..],
            tb,
            ci,
            accumulate,
        )
    };
    if per_entry {
        // Group tiny entries so each rayon task carries enough work.
        let group = (Split::DEFAULT.min_macs / macs.max(1)).clamp(1, batch.div_ceil(threads));
        c[..batch * m * n]
            .par_chunks_mut(group * m * n)
            .enumerate()
            .for_each(|(g, cg)| {
                for (j, ci) in cg.chunks_mut(m * n).enumerate() {
                    entry(g * group + j, ci, &one);
                }
            });
    } else {
        for (i, ci) in c[..batch * m * n].chunks_mut(m * n).enumerate() {
            entry(i, ci, &Split::DEFAULT);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::gemm::gemm_naive;
    use crate::tensor::SeededRng;

    use crate::tensor::gemm::test_util::{bits, pool};

    #[test]
    fn batched_matches_naive_and_is_bitwise_identical_across_thread_counts() {
        let mut rng = SeededRng::new(6);
        // Small entries (spread over the pool) and large ones (split one by one).
        for &(batch, m, k, n) in &[(13usize, 7usize, 33usize, 9usize), (3, 130, 70, 40)] {
            for (b_shared, tb) in [(false, Transpose::T), (true, Transpose::N)] {
                let a = rng.normal_vec(batch * m * k);
                let b = rng.normal_vec(if b_shared { k * n } else { batch * k * n });
                let b_step = if b_shared { 0 } else { k * n };
                let run = |threads: usize| {
                    let mut c = vec![1.0; batch * m * n];
                    pool(threads).install(|| {
                        gemm_batched(
                            batch,
                            m,
                            k,
                            n,
                            &a,
                            m * k,
                            Transpose::N,
                            &b,
                            b_step,
                            tb,
                            &mut c,
                            true,
                        )
                    });
                    c
                };
                let got = run(2);
                assert_eq!(bits(&run(1)), bits(&got));
                assert_eq!(bits(&run(3)), bits(&got));
                let mut want = vec![1.0; batch * m * n];
                for i in 0..batch {
                    gemm_naive(
                        m,
                        k,
                        n,
                        &a[i * m * k..],
                        Transpose::N,
                        &b[i * b_step..],
                        tb,
                        &mut want[i * m * n..(i + 1) * m * n],
                        true,
                    );
                }
                for (x, y) in got.iter().zip(&want) {
                    assert!(
                        (x - y).abs() < 1e-4,
                        "batched {batch}x{m}x{k}x{n}: {x} vs {y}"
                    );
                }
            }
        }
    }
}
