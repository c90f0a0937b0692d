//! Single-precision matrix multiply: `C[M,N] (+)= op(A) · op(B)`, and its
//! batched form.
//!
//! Three kernels, all giving the bits of matrixmultiply's AVX2+FMA kernel where
//! that is the one it would run (AVX2+FMA without AVX-512): few rows of `A·Bᵀ` go to
//! `small_m.rs`, which does not pack B; everything else to the packed 6×16 kernel of
//! `packed.rs`; elsewhere `matrixmultiply::sgemm` itself (which picks AVX2/AVX-512
//! kernels at run time). A fourth, `packed_b.rs`, takes a weight packed ahead of time
//! and is called by inference through `autograd::packed_weights`, not from here.
//!
//! Threads: we split C ourselves rather than use matrixmultiply's own threading:
//! PERF-BASELINES measured our split faster at every shape, and it keeps the result
//! bitwise identical whatever the number of threads. That holds because every
//! element of C is summed over `k` in the same order (fixed `KC` blocks, one
//! micro-kernel lane per element) wherever the element sits in the block it was
//! handed, so cutting C into bands changes which call computes an element but never
//! how. Each band is one kernel call that packs its own operands: sharing one
//! packed B between the threads (tried: one call, rows cut over the pool after
//! packing B together) measured up to 25 % slower at 2 threads on small shapes and
//! no faster on large ones, as the extra parallel step waits for the slower task
//! and 6-row tiles balance worse than 16-aligned bands.
//!
//! [`gemm_naive`] is the reference kernel the fast one is tested against.

use rayon::prelude::*;

mod batched;
mod packed;
pub mod packed_b;
mod small_m;
pub use batched::gemm_batched;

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

/// How [`gemm_with`] cuts C into bands for the rayon pool. [`Split::DEFAULT`]
/// is what [`gemm`] uses; the fields are public so the GEMM bench can measure
/// alternatives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Split {
    /// Below this many multiply-adds one kernel call beats handing work to rayon.
    pub min_macs: usize,
    /// Bands are rounded to this many rows (or columns), so that no band
    /// starts with a ragged micro-panel of the kernel (8 on AVX2, 16 on AVX-512).
    /// A multiple of 8 also keeps matrixmultiply's 8×8 edge tiles, whose last
    /// addition differs in the sign of a zero, where one call on all of C has them.
    pub align: usize,
    /// Bands per rayon thread. More than one lets work stealing even out a
    /// thread that was descheduled, at the price of packing B once more per band.
    pub bands_per_thread: usize,
    /// Smallest band worth its own packing, in rows (or columns).
    pub min_band: usize,
    /// Cut the longer side of C (columns when `N > M`) rather than always rows
    /// first. A row band packs all of B again and a column band all of A, so
    /// cutting the longer side packs the smaller operand twice.
    pub longer_side: bool,
    /// Up to this many rows, `A·Bᵀ` (a Linear layer's layout) skips matrixmultiply
    /// for the kernel of `small_m.rs`, which does not pack B and gives the same bits
    /// (0 turns it off).
    pub small_m: usize,
    /// Use the 6×16 kernel of `packed.rs` instead of matrixmultiply where it gives
    /// the same bits (AVX2+FMA without AVX-512); `false` keeps matrixmultiply.
    pub packed: bool,
}

impl Split {
    /// The split [`gemm`] uses, chosen by `cargo bench --bench gemm`.
    pub const DEFAULT: Split = Split {
        min_macs: 1 << 16,
        align: 16,
        bands_per_thread: 1,
        min_band: 16,
        longer_side: true,
        small_m: 64,
        packed: true,
    };

    /// Band size for cutting `len` rows (or columns) over `threads`, or `None`
    /// when `len` is too short to give every thread a band.
    fn band(&self, len: usize, threads: usize) -> Option<usize> {
        if len < threads * self.min_band.max(self.align) {
            return None;
        }
        let bands = threads * self.bands_per_thread.max(1);
        let per = len.div_ceil(bands).div_ceil(self.align) * self.align;
        Some(per.max(self.min_band))
    }
}

/// `C[M,N] = op(A)·op(B)` (or `C += …` when `accumulate`), all row-major.
///
/// Layouts: `a` holds `M·K` values (`[M,K]`, or `[K,M]` when `ta == T`), `b`
/// holds `K·N` values (`[K,N]`, or `[N,K]` when `tb == T`), `c` holds `M·N`.
/// Work is split over the current rayon pool by bands of rows or of columns of
/// C, as [`Split::DEFAULT`] says.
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
    gemm_with(&Split::DEFAULT, m, k, n, a, ta, b, tb, c, accumulate);
}

/// [`gemm`] with an explicit [`Split`].
#[allow(clippy::too_many_arguments)]
pub fn gemm_with(
    split: &Split,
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
            c[..m * n].fill(0.0);
        }
        return;
    }
    let threads = rayon::current_num_threads();
    if ta == Transpose::N && tb == Transpose::T && m <= split.small_m && small_m::available() {
        let split_n = threads > 1 && m * n * k >= split.min_macs;
        small_m::gemm_small_m_nt(m, k, n, a, b, c, accumulate, split_n);
        return;
    }
    let (rsa, csa) = operand_strides(m, k, ta);
    let (rsb, csb) = operand_strides(k, n, tb);
    let mode = Mode {
        accumulate,
        packed: split.packed && small_m::available(),
    };
    let c = &mut c[..m * n];
    if threads <= 1 || m * n * k < split.min_macs {
        // SAFETY: the strides describe exactly the lengths checked above.
        unsafe { block(m, k, n, a, rsa, csa, b, rsb, csb, mode, c.as_mut_ptr(), n) };
        return;
    }
    let by_rows = split.band(m, threads);
    let by_cols = split.band(n, threads);
    let cols_first = split.longer_side && n > m && by_cols.is_some();
    match (by_rows, by_cols) {
        (Some(rows_per), _) if !cols_first => {
            // SAFETY: as documented on the function.
            unsafe { row_bands(rows_per, m, k, n, a, rsa, csa, b, rsb, csb, mode, c) }
        }
        (_, Some(cols_per)) => {
            // SAFETY: as documented on the function.
            unsafe { col_bands(cols_per, m, k, n, a, rsa, csa, b, rsb, csb, mode, c) }
        }
        _ => {
            // SAFETY: as in the single-call case above.
            unsafe { block(m, k, n, a, rsa, csa, b, rsb, csb, mode, c.as_mut_ptr(), n) }
        }
    }
}

/// Splits C (`[M, N]`, row-major) into bands of `rows_per` rows, one kernel
/// call per band over the pool. Safety: the strides must describe `a` and `b`
/// for the logical `[M, K]` and `[K, N]` operands.
#[allow(clippy::too_many_arguments)]
unsafe fn row_bands(
    rows_per: usize,
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    rsa: isize,
    csa: isize,
    b: &[f32],
    rsb: isize,
    csb: isize,
    mode: Mode,
    c: &mut [f32],
) {
    debug_assert_eq!(c.len(), m * n);
    c.par_chunks_mut(rows_per * n)
        .enumerate()
        .for_each(|(i, c_band)| {
            let rows = c_band.len() / n;
            let a_off = (i * rows_per) as isize * rsa;
            // SAFETY: the band starts at row i·rows_per of A and C and holds `rows` rows.
            unsafe {
                block(
                    rows,
                    k,
                    n,
                    &a[a_off as usize..],
                    rsa,
                    csa,
                    b,
                    rsb,
                    csb,
                    mode,
                    c_band.as_mut_ptr(),
                    n,
                )
            };
        });
}

/// Splits C (`[M, N]`, row-major) into bands of `cols_per` columns. The bands
/// are strided, so each task gets a raw pointer to its disjoint column range.
/// Safety: as for [`row_bands`].
#[allow(clippy::too_many_arguments)]
unsafe fn col_bands(
    cols_per: usize,
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    rsa: isize,
    csa: isize,
    b: &[f32],
    rsb: isize,
    csb: isize,
    mode: Mode,
    c: &mut [f32],
) {
    debug_assert_eq!(c.len(), m * n);
    let c_ptr = SendPtr(c.as_mut_ptr());
    (0..n.div_ceil(cols_per)).into_par_iter().for_each(|j| {
        let c0 = j * cols_per;
        let cols = cols_per.min(n - c0);
        let b_off = (c0 as isize * csb) as usize;
        // SAFETY: columns [c0, c0+cols) of C are written by this task alone,
        // and B's columns from c0 on lie inside `b`.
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
                mode,
                c_ptr.get().add(c0),
                n,
            )
        };
    });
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

/// How [`block`] computes: whether it adds to C, and whether with the kernel of
/// `packed.rs` rather than matrixmultiply (same bits either way).
#[derive(Clone, Copy)]
struct Mode {
    accumulate: bool,
    packed: bool,
}

/// One kernel call on a block; C is row-major with row stride `ldc`. Safety: the
/// strides describe `a` and `b` for the logical `[M, K]` and `[K, N]` operands,
/// `c` holds `[M, ldc]` and no one else writes this block meanwhile; `mode.packed`
/// only where `small_m::available()`.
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
    mode: Mode,
    c: *mut f32,
    ldc: usize,
) {
    if mode.packed {
        let a = packed::Operand {
            ptr: a.as_ptr(),
            rs: rsa,
            cs: csa,
        };
        let b = packed::Operand {
            ptr: b.as_ptr(),
            rs: rsb,
            cs: csb,
        };
        // SAFETY: as documented on the function; m, k, n > 0 (checked by gemm_with).
        unsafe { packed::gemm_packed(m, k, n, a, b, mode.accumulate, c, ldc) };
        return;
    }
    let beta = if mode.accumulate { 1.0 } else { 0.0 };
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

/// Whether this CPU runs the AVX2+FMA kernels (checked once, then cached by std).
fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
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

/// Helpers shared by the GEMM test modules (here, `batched.rs`, `packed.rs`, `small_m.rs`).
#[cfg(test)]
pub(crate) mod test_util {
    /// A pool of exactly `threads` workers, for thread-count identity tests.
    pub fn pool(threads: usize) -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
    }

    /// The bit patterns of `v`, for exact comparisons that also catch -0.0 and NaN payloads.
    pub fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Runs `fast` and [`super::gemm_naive`] on one random `m×k×n` product (layouts
    /// `ta`, `tb`, onto random C when `acc`) and asserts they agree within `4e-5·√k`.
    pub fn assert_near_naive(
        what: &str,
        (m, k, n): (usize, usize, usize),
        (ta, tb): (super::Transpose, super::Transpose),
        acc: bool,
        fast: impl FnOnce(&[f32], &[f32], &mut [f32]),
    ) {
        let mut rng = crate::tensor::SeededRng::new((m * 1000 + k * 10 + n) as u64);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(k * n);
        let c0 = rng.normal_vec(m * n);
        let (mut got, mut want) = (c0.clone(), c0);
        fast(&a, &b, &mut got);
        super::gemm_naive(m, k, n, &a, ta, &b, tb, &mut want, acc);
        let tol = 1e-5 * (k as f32).sqrt().max(1.0) * 4.0;
        for (i, (x, y)) in got.iter().zip(&want).enumerate() {
            assert!(
                (x - y).abs() <= tol,
                "{what} {m}x{k}x{n} {ta:?}{tb:?} acc={acc}: element {i}: {x} vs {y}"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::SeededRng;

    fn check(m: usize, k: usize, n: usize, ta: Transpose, tb: Transpose, acc: bool) {
        test_util::assert_near_naive("gemm", (m, k, n), (ta, tb), acc, |a, b, c| {
            gemm(m, k, n, a, ta, b, tb, c, acc)
        });
    }

    use crate::tensor::gemm::test_util::{bits, pool};

    #[test]
    fn fast_matches_naive_on_odd_shapes() {
        let sizes = [1, 7, 33, 129];
        pool(2).install(|| {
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
    fn split_is_bitwise_identical_across_thread_counts() {
        let mut rng = SeededRng::new(5);
        let k = 70;
        let a = rng.normal_vec(300 * k);
        let b = rng.normal_vec(k * 300);
        // Row split (many rows), column split (few rows), and too small to split.
        for &(m, n) in &[(300, 90), (3, 300), (5, 9)] {
            for (ta, tb) in [(Transpose::N, Transpose::T), (Transpose::T, Transpose::N)] {
                let run = |threads: usize, split: Split| {
                    let mut c = vec![0.0; m * n];
                    pool(threads)
                        .install(|| gemm_with(&split, m, k, n, &a, ta, &b, tb, &mut c, false));
                    bits(&c)
                };
                let one = run(1, Split::DEFAULT);
                assert_eq!(
                    one,
                    run(2, Split::DEFAULT),
                    "{m}x{n} {ta:?}{tb:?} 2 threads"
                );
                assert_eq!(
                    one,
                    run(3, Split::DEFAULT),
                    "{m}x{n} {ta:?}{tb:?} 3 threads"
                );
                // Finer bands than the default give the same bits too.
                let fine = Split {
                    min_macs: 0,
                    align: 8,
                    bands_per_thread: 4,
                    min_band: 8,
                    longer_side: false,
                    small_m: Split::DEFAULT.small_m,
                    packed: Split::DEFAULT.packed,
                };
                assert_eq!(one, run(3, fine), "{m}x{n} {ta:?}{tb:?} fine bands");
            }
        }
    }

    #[test]
    fn bands_respect_alignment_and_minimum() {
        let s = Split::DEFAULT;
        assert_eq!(s.band(1024, 2), Some(512));
        assert_eq!(s.band(100, 2), Some(64));
        assert_eq!(s.band(31, 2), None);
        let fine = Split {
            bands_per_thread: 4,
            align: 8,
            min_band: 64,
            ..s
        };
        assert_eq!(fine.band(1024, 2), Some(128));
        assert_eq!(fine.band(200, 2), Some(64));
    }

    #[test]
    #[should_panic(expected = "gemm: buffers too short for M=2 K=3 N=4")]
    fn short_buffers_name_the_op() {
        let mut c = vec![0.0; 8];
        gemm(
            2,
            3,
            4,
            &[0.0; 6],
            Transpose::N,
            &[0.0; 11],
            Transpose::N,
            &mut c,
            false,
        );
    }
}
