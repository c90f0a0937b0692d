//! Single-precision matrix multiply: `C[M,N] (+)= op(A) · op(B)`.
//!
//! The fast path calls `matrixmultiply::sgemm` (which picks AVX2/AVX-512 kernels
//! at run time) on blocks of C, and spreads the blocks over the rayon pool we are
//! already inside. We split C ourselves rather than use matrixmultiply's own
//! threading: PERF-BASELINES measured our split faster at every shape, and it
//! keeps the result bitwise identical whatever the number of threads, because
//! each element of C is still summed by one kernel call in the same order.
//!
//! [`gemm_naive`] is the reference kernel the fast one is tested against.

/// Whether an operand is stored as written (`N`) or transposed (`T`).
///
/// `A` is logically `[M, K]`: stored `[M, K]` with `N`, `[K, M]` with `T`.
/// `B` is logically `[K, N]`: stored `[K, N]` with `N`, `[N, K]` with `T`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transpose {
    /// Stored as the logical matrix, row-major.
    N,
    /// Stored as the transpose of the logical matrix, row-major.
    T,
}

/// Row and column strides of a logical `[rows, cols]` operand stored row-major,
/// transposed or not.
fn operand_strides(rows: usize, cols: usize, t: Transpose) -> (isize, isize) {
    match t {
        Transpose::N => (cols as isize, 1),
        Transpose::T => (1, rows as isize),
    }
}

/// Below this many multiply-adds one kernel call beats handing work to rayon.
const PARALLEL_MIN_MACS: usize = 1 << 16;

/// Row blocks are rounded to this many rows so that no thread gets a ragged
/// micro-panel (the AVX2 and AVX-512 kernels of matrixmultiply use 8 or 16 rows).
const ROW_ALIGN: usize = 16;

/// `C[M,N] = op(A)·op(B)` (or `C += …` when `accumulate`), all row-major.
///
/// Layouts: `a` holds `M·K` values (`[M,K]`, or `[K,M]` when `ta == T`), `b`
/// holds `K·N` values (`[K,N]`, or `[N,K]` when `tb == T`), `c` holds `M·N`.
/// Work is split over the current rayon pool by rows of C, or by columns when
/// there are too few rows to go round.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    ta: Transpose,
    b: &[f32],
    tb: Transpose,
    c: &mut [f32],
    accumulate: bool,
) {
    check_lengths("gemm", m, k, n, a, b, c);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c.fill(0.0);
        }
        return;
    }
    let (rsa, csa) = operand_strides(m, k, ta);
    let (rsb, csb) = operand_strides(k, n, tb);
    let beta = if accumulate { 1.0 } else { 0.0 };
    let threads = rayon::current_num_threads();
    let parts = if m * n * k < PARALLEL_MIN_MACS {
        1
    } else {
        threads
    };
    if parts <= 1 {
        // SAFETY: the strides describe exactly the lengths checked above.
        unsafe { block(m, k, n, a, rsa, csa, b, rsb, csb, beta, c.as_mut_ptr(), n) };
        return;
    }
    if m >= parts * ROW_ALIGN {
        // Split C by rows: each thread owns a contiguous band of C.
        let rows_per = m.div_ceil(parts).div_ceil(ROW_ALIGN) * ROW_ALIGN;
        rayon::scope(|s| {
            for (i, c_band) in c.chunks_mut(rows_per * n).enumerate() {
                let r0 = i * rows_per;
                let rows = c_band.len() / n;
                let a_off = (r0 as isize * rsa) as usize;
                s.spawn(move |_| {
                    // SAFETY: the band starts at row r0 of A and C and holds `rows` rows.
                    unsafe {
                        block(
                            rows,
                            k,
                            n,
                            &a[a_off..],
                            rsa,
                            csa,
                            b,
                            rsb,
                            csb,
                            beta,
                            c_band.as_mut_ptr(),
                            n,
                        )
                    };
                });
            }
        });
    } else {
        // Split C by columns: bands are strided, so hand out raw pointers to
        // disjoint column ranges.
        let cols_per = n.div_ceil(parts).div_ceil(ROW_ALIGN) * ROW_ALIGN;
        let c_ptr = SendPtr(c.as_mut_ptr());
        rayon::scope(|s| {
            let mut c0 = 0;
            while c0 < n {
                let cols = cols_per.min(n - c0);
                let b_off = (c0 as isize * csb) as usize;
                s.spawn(move |_| {
                    // SAFETY: columns [c0, c0+cols) of C are written by this task alone.
                    unsafe {
                        block(
                            m,
                            k,
                            cols,
                            a,
                            rsa,
                            csa,
                            &b[b_off..],
                            rsb,
                            csb,
                            beta,
                            c_ptr.get().add(c0),
                            n,
                        )
                    };
                });
                c0 += cols;
            }
        });
    }
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: only used to hand disjoint column ranges of one buffer to scoped tasks.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// One matrixmultiply call on a block; C is row-major with row stride `ldc`.
#[allow(clippy::too_many_arguments)]
unsafe fn block(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    rsa: isize,
    csa: isize,
    b: &[f32],
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    ldc: usize,
) {
    matrixmultiply::sgemm(
        m,
        k,
        n,
        1.0,
        a.as_ptr(),
        rsa,
        csa,
        b.as_ptr(),
        rsb,
        csb,
        beta,
        c,
        ldc as isize,
        1,
    );
}

fn check_lengths(op: &str, m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &[f32]) {
    assert!(
        a.len() >= m * k && b.len() >= k * n && c.len() >= m * n,
        "{op}: buffers too short for M={m} K={k} N={n}: a {} (need {}), b {} (need {}), c {} (need {})",
        a.len(),
        m * k,
        b.len(),
        k * n,
        c.len(),
        m * n
    );
}

/// Reference kernel: the textbook triple loop, in f64 accumulation so it is an
/// independent check on the fast path's rounding. Same layout rules as [`gemm`].
#[allow(clippy::too_many_arguments)]
pub fn gemm_naive(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    ta: Transpose,
    b: &[f32],
    tb: Transpose,
    c: &mut [f32],
    accumulate: bool,
) {
    check_lengths("gemm_naive", m, k, n, a, b, c);
    let (rsa, csa) = operand_strides(m, k, ta);
    let (rsb, csb) = operand_strides(k, n, tb);
    for i in 0..m {
        for j in 0..n {
            let mut acc = 0.0f64;
            for p in 0..k {
                let av = a[i * rsa as usize + p * csa as usize] as f64;
                let bv = b[p * rsb as usize + j * csb as usize] as f64;
                acc += av * bv;
            }
            let prev = if accumulate { c[i * n + j] as f64 } else { 0.0 };
            c[i * n + j] = (prev + acc) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::SeededRng;

    fn check(m: usize, k: usize, n: usize, ta: Transpose, tb: Transpose, acc: bool) {
        let mut rng = SeededRng::new((m * 1000 + k * 10 + n) as u64);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(k * n);
        let c0 = rng.normal_vec(m * n);
        let mut fast = c0.clone();
        let mut slow = c0.clone();
        gemm(m, k, n, &a, ta, &b, tb, &mut fast, acc);
        gemm_naive(m, k, n, &a, ta, &b, tb, &mut slow, acc);
        let tol = 1e-5 * (k as f32).sqrt().max(1.0) * 4.0;
        for (i, (x, y)) in fast.iter().zip(&slow).enumerate() {
            assert!(
                (x - y).abs() <= tol,
                "gemm {m}x{k}x{n} {ta:?}{tb:?} acc={acc}: element {i}: {x} vs {y}"
            );
        }
    }

    #[test]
    fn fast_matches_naive_on_odd_shapes() {
        let sizes = [1, 7, 33, 129];
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| {
            for &m in &sizes {
                for &k in &sizes {
                    for &n in &sizes {
                        for ta in [Transpose::N, Transpose::T] {
                            for tb in [Transpose::N, Transpose::T] {
                                check(m, k, n, ta, tb, (m + n) % 2 == 0);
                            }
                        }
                    }
                }
            }
        });
    }

    #[test]
    fn split_is_bitwise_identical_to_one_thread() {
        let (m, k, n) = (300, 70, 90);
        let mut rng = SeededRng::new(5);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(k * n);
        let run = |threads: usize, mm: usize, nn: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut c = vec![0.0; mm * nn];
            pool.install(|| gemm(mm, k, nn, &a, Transpose::N, &b, Transpose::T, &mut c, false));
            c
        };
        // Row split (many rows) and column split (few rows).
        assert_eq!(
            run(1, m, n).iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            run(2, m, n).iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(
            run(1, 3, n).iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            run(2, 3, n).iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }
}
