//! `C[M,N] (+)= A[M,K] · B[N,K]ᵀ` for few rows M: a Linear layer applied to a handful
//! of tokens, as in generation (2 persons × 2 guidance branches × 5 tokens = 20 rows).
//!
//! Why a second kernel: matrixmultiply packs B into its own panel layout on every
//! call. With few rows of A that packing is most of the work, because each weight is
//! read, written packed, and read again for only M multiply-adds. Here B's rows are
//! already contiguous in K (a Linear weight `[out, in]`), so each tile of 4 rows of A
//! and 3 rows of B is reduced straight from memory into twelve 8-lane accumulators:
//! every weight is read once per call.
//!
//! Summation order, the same for every element wherever it sits: lanes accumulate
//! `k ≡ l (mod 8)` in increasing k with fused multiply-adds, the eight lanes are added
//! in a fixed tree, then the `K mod 8` tail is added in increasing k, then C (when
//! accumulating). Tiles at the ragged edges use the same code with fewer rows, so
//! splitting N over threads cannot change a bit.

use super::SendPtr;
use rayon::prelude::*;

/// Rows of A per tile.
const MR: usize = 4;
/// Rows of B (columns of C) per tile.
const NR: usize = 3;

/// `C[M,N] = A·Bᵀ` (or `C +=` when `accumulate`), A `[M,K]` and B `[N,K]` and C
/// `[M,N]` row-major; columns of C are cut into `threads` bands of whole tiles when
/// `split` (the caller decides, as for the other kernels).
pub(super) fn gemm_small_m_nt(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
    split: bool,
) {
    debug_assert!(a.len() >= m * k && b.len() >= n * k && c.len() >= m * n);
    let threads = rayon::current_num_threads();
    let tiles = n.div_ceil(NR);
    let c_ptr = SendPtr(c.as_mut_ptr());
    if !split || threads <= 1 || tiles < 2 {
        // SAFETY: columns 0..n of the m rows of C lie in `c`.
        unsafe { columns(0, n, m, k, n, a, b, c_ptr, accumulate) };
        return;
    }
    let per = tiles.div_ceil(threads) * NR;
    (0..n.div_ceil(per)).into_par_iter().for_each(|band| {
        let j0 = band * per;
        // SAFETY: each band writes its own columns [j0, j0+per) of C.
        unsafe { columns(j0, per.min(n - j0), m, k, n, a, b, c_ptr, accumulate) };
    });
}

/// Columns `j0..j0+cols` of C. Safety: `c` points at `[M, ldc]` row-major storage
/// that holds those columns, and no one else writes them meanwhile.
#[allow(clippy::too_many_arguments)]
unsafe fn columns(
    j0: usize,
    cols: usize,
    m: usize,
    k: usize,
    ldc: usize,
    a: &[f32],
    b: &[f32],
    c: SendPtr,
    accumulate: bool,
) {
    let avx2 = super::has_avx2_fma();
    let mut j = j0;
    while j < j0 + cols {
        let nr = NR.min(j0 + cols - j);
        let mut i = 0;
        while i < m {
            let mr = MR.min(m - i);
            let (ap, bp) = (a.as_ptr().add(i * k), b.as_ptr().add(j * k));
            let cp = c.get().add(i * ldc + j);
            tile(avx2, mr, nr, k, ap, bp, cp, ldc, accumulate);
            i += mr;
        }
        j += nr;
    }
}

/// Dispatches one `mr × nr` tile to its monomorphised kernel.
#[allow(clippy::too_many_arguments)]
unsafe fn tile(
    avx2: bool,
    mr: usize,
    nr: usize,
    k: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    acc: bool,
) {
    macro_rules! go {
        ($m:literal, $n:literal) => {{
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                return avx2_tile::<$m, $n>(k, a, b, c, ldc, acc);
            }
            let _ = avx2;
            portable_tile::<$m, $n>(k, a, b, c, ldc, acc)
        }};
    }
    match (mr, nr) {
        (4, 3) => go!(4, 3),
        (4, 2) => go!(4, 2),
        (4, 1) => go!(4, 1),
        (3, 3) => go!(3, 3),
        (3, 2) => go!(3, 2),
        (3, 1) => go!(3, 1),
        (2, 3) => go!(2, 3),
        (2, 2) => go!(2, 2),
        (2, 1) => go!(2, 1),
        (1, 3) => go!(1, 3),
        (1, 2) => go!(1, 2),
        _ => go!(1, 1),
    }
}

/// Adds the eight lanes in the fixed tree ((l0+l4)+(l2+l6)) + ((l1+l5)+(l3+l7)).
#[inline(always)]
fn lane_sum(v: [f32; 8]) -> f32 {
    let q = [v[0] + v[4], v[1] + v[5], v[2] + v[6], v[3] + v[7]];
    let h = [q[0] + q[2], q[1] + q[3]];
    h[0] + h[1]
}

/// The tail and the store, shared by both kernels so they round alike.
#[inline(always)]
unsafe fn finish(
    s: f32,
    kv: usize,
    k: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    acc: bool,
) {
    let mut s = s;
    for q in kv..k {
        s = (*a.add(q)).mul_add(*b.add(q), s);
    }
    *c = if acc { *c + s } else { s };
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2_tile<const M: usize, const N: usize>(
    k: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    acc: bool,
) {
    use std::arch::x86_64::*;
    let mut s = [[_mm256_setzero_ps(); N]; M];
    let kv = k / 8 * 8;
    let mut p = 0;
    while p < kv {
        let mut bv = [_mm256_setzero_ps(); N];
        for (j, v) in bv.iter_mut().enumerate() {
            *v = _mm256_loadu_ps(b.add(j * k + p));
        }
        for (i, row) in s.iter_mut().enumerate() {
            let av = _mm256_loadu_ps(a.add(i * k + p));
            for (sv, &w) in row.iter_mut().zip(&bv) {
                *sv = _mm256_fmadd_ps(av, w, *sv);
            }
        }
        p += 8;
    }
    for (i, row) in s.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            let mut lanes = [0.0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), *v);
            let (ai, bj) = (a.add(i * k), b.add(j * k));
            finish(lane_sum(lanes), kv, k, ai, bj, c.add(i * ldc + j), acc);
        }
    }
}

/// The same arithmetic on plain arrays, for CPUs without AVX2+FMA.
unsafe fn portable_tile<const M: usize, const N: usize>(
    k: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    acc: bool,
) {
    let kv = k / 8 * 8;
    for i in 0..M {
        for j in 0..N {
            let (ai, bj) = (a.add(i * k), b.add(j * k));
            let mut lanes = [0.0f32; 8];
            for p in (0..kv).step_by(8) {
                for (l, s) in lanes.iter_mut().enumerate() {
                    *s = (*ai.add(p + l)).mul_add(*bj.add(p + l), *s);
                }
            }
            finish(lane_sum(lanes), kv, k, ai, bj, c.add(i * ldc + j), acc);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::gemm::{gemm_naive, Transpose};
    use crate::tensor::SeededRng;

    fn pool(threads: usize) -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
    }

    #[test]
    fn matches_naive_on_every_edge_tile() {
        for m in 1..=9 {
            for n in [1, 2, 3, 4, 5, 7, 13] {
                for k in [1, 7, 8, 9, 33, 130] {
                    let mut rng = SeededRng::new((m * 100 + n * 10 + k) as u64);
                    let a = rng.normal_vec(m * k);
                    let b = rng.normal_vec(n * k);
                    let c0 = rng.normal_vec(m * n);
                    for acc in [false, true] {
                        let mut fast = c0.clone();
                        let mut slow = c0.clone();
                        pool(2).install(|| gemm_small_m_nt(m, k, n, &a, &b, &mut fast, acc, true));
                        gemm_naive(m, k, n, &a, Transpose::N, &b, Transpose::T, &mut slow, acc);
                        let tol = 1e-5 * (k as f32).sqrt() * 4.0;
                        for (x, y) in fast.iter().zip(&slow) {
                            assert!((x - y).abs() <= tol, "{m}x{k}x{n} acc={acc}: {x} vs {y}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn bits_do_not_depend_on_threads_or_row_count() {
        let (m, k, n) = (20, 517, 301);
        let mut rng = SeededRng::new(9);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(n * k);
        let run = |threads: usize, rows: usize| {
            let mut c = vec![0.0; rows * n];
            pool(threads).install(|| gemm_small_m_nt(rows, k, n, &a, &b, &mut c, false, true));
            c.iter().map(|x| x.to_bits()).collect::<Vec<u32>>()
        };
        let one = run(1, m);
        assert_eq!(one, run(2, m));
        assert_eq!(one, run(3, m));
        // The first 7 rows alone (other edge tiles) give the same bits as in the full call.
        assert_eq!(&one[..7 * n], &run(2, 7)[..]);
    }

    #[test]
    fn avx2_and_portable_kernels_give_the_same_bits() {
        let (m, k, n) = (4, 300, 3);
        let mut rng = SeededRng::new(4);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(n * k);
        let (mut x, mut y) = (vec![0.0; m * n], vec![0.0; m * n]);
        // SAFETY: the buffers hold a 4x3 tile with row stride n.
        unsafe {
            tile(
                super::super::has_avx2_fma(),
                4,
                3,
                k,
                a.as_ptr(),
                b.as_ptr(),
                x.as_mut_ptr(),
                n,
                false,
            );
            tile(
                false,
                4,
                3,
                k,
                a.as_ptr(),
                b.as_ptr(),
                y.as_mut_ptr(),
                n,
                false,
            );
        }
        // Same lanes, same fused multiply-adds, same tree: the very same bits.
        assert_eq!(x, y);
    }
}
