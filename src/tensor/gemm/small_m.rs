//! `C[M,N] (+)= A[M,K] · B[N,K]ᵀ` for few rows M: a Linear layer applied to a handful
//! of tokens, as in generation (2 persons × 2 guidance branches × 5 tokens = 20 rows).
//!
//! Why a second kernel: matrixmultiply packs B into its own panel layout on every
//! call. With few rows of A that packing is most of the work, because each weight is
//! read, written packed, and read again for only M multiply-adds. Here only A (small)
//! is packed, transposed into groups of 8 rows, and B's rows (a Linear weight
//! `[out, in]`, contiguous in K) are read in place, once per block of up to 24 rows.
//!
//! Bits: every element is computed exactly as matrixmultiply's AVX2+FMA kernel does,
//! so a row's result does not depend on how many rows share the call (nor on the
//! thread count): within each block of [`KC`] = 256 values of k (matrixmultiply's
//! `S_KC`), one fused multiply-add chain in increasing k from zero; the first block
//! is stored as `s + 0` (or added to C when accumulating), each later block added to
//! C. The path is used only where matrixmultiply runs that kernel (AVX2+FMA without
//! AVX-512); `small_m_matches_matrixmultiply_bit_for_bit` checks it.

use super::SendPtr;
use rayon::prelude::*;

/// matrixmultiply's k-block for f32 (`archparam::S_KC`).
const KC: usize = 256;
/// Rows of A per register group (one 8-lane vector).
const LANES: usize = 8;
/// Columns of C (rows of B) per tile: 3 × 4, 2 × 6 or 1 × 12 (see [`groups_for`]).
const NR: usize = 12;

/// Whether this CPU runs the kernel whose bits this path reproduces.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        super::has_avx2_fma() && !std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `C[M,N] = A·Bᵀ` (or `C +=` when `accumulate`), A `[M,K]` and B `[N,K]` and C
/// `[M,N]` row-major; columns of C are cut into one band of whole tiles per thread
/// when `split`. Only call where [`available`] holds.
#[allow(clippy::too_many_arguments)]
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
    assert!(available(), "gemm_small_m_nt: needs AVX2+FMA");
    debug_assert!(a.len() >= m * k && b.len() >= n * k && c.len() >= m * n);
    // Aᵀ in groups of 8 rows: packed[g][p][l] = A[8g + l][p], zero past row M.
    let groups = m.div_ceil(LANES);
    let mut packed = vec![0.0f32; groups * k * LANES];
    for (i, row) in a[..m * k].chunks_exact(k).enumerate() {
        let (g, l) = (i / LANES, i % LANES);
        let dst = &mut packed[g * k * LANES..(g + 1) * k * LANES];
        for (p, &v) in row.iter().enumerate() {
            dst[p * LANES + l] = v;
        }
    }
    let threads = rayon::current_num_threads();
    let tiles = n.div_ceil(NR);
    let c_ptr = SendPtr(c.as_mut_ptr());
    let packed = &packed[..];
    if !split || threads <= 1 || tiles < 2 {
        // SAFETY: columns 0..n of the m rows of C lie in `c`; AVX2+FMA asserted above.
        unsafe { columns(0, n, m, k, n, packed, b, c_ptr, accumulate) };
        return;
    }
    let per = tiles.div_ceil(threads) * NR;
    (0..n.div_ceil(per)).into_par_iter().for_each(|band| {
        let j0 = band * per;
        // SAFETY: each band writes its own columns [j0, j0+per) of C.
        unsafe { columns(j0, per.min(n - j0), m, k, n, packed, b, c_ptr, accumulate) };
    });
}

/// Groups of 8 rows for the next row block of `left` rows: up to three groups go
/// through B together. With G groups a tile has `G · N` accumulators, and the tile
/// width N is chosen so that they, the G loads of A and one broadcast of B fill the
/// 16 vector registers: 3 × 4, 2 × 6, or 1 × 12 for the last few rows. Fewer than
/// 12 accumulators would leave the FMA units waiting on each chain's latency (two
/// units, four cycles each), and a block of rows that fits in one pass reads B once.
fn groups_for(left: usize) -> usize {
    left.div_ceil(LANES).min(3)
}

/// The tile width for `g` groups (see [`groups_for`]); each divides [`NR`].
fn width_for(g: usize) -> usize {
    match g {
        3 => 3,
        2 => 6,
        _ => 12,
    }
}

/// Columns `j0..j0+cols` of C. Safety: `c` points at `[M, ldc]` row-major storage
/// that holds those columns, no one else writes them meanwhile, and the CPU has
/// AVX2+FMA.
///
/// The columns go in tiles of [`NR`] = 12 (whose B rows stay in L1 while every row
/// block of A passes over them); each row block cuts a tile into its own widths.
#[allow(clippy::too_many_arguments)]
unsafe fn columns(
    j0: usize,
    cols: usize,
    m: usize,
    k: usize,
    ldc: usize,
    packed: &[f32],
    b: &[f32],
    c: SendPtr,
    acc: bool,
) {
    let mut j = j0;
    while j < j0 + cols {
        let tile_cols = NR.min(j0 + cols - j);
        let mut i = 0;
        while i < m {
            let g = groups_for(m - i);
            let rows = (g * LANES).min(m - i);
            let width = width_for(g);
            let mut jj = j;
            while jj < j + tile_cols {
                let nr = width.min(j + tile_cols - jj);
                let ap = packed.as_ptr().add(i * k);
                let bp = b.as_ptr().add(jj * k);
                let cp = c.get().add(i * ldc + jj);
                tile(g, nr, k, ap, bp, cp, ldc, rows, acc);
                jj += nr;
            }
            i += rows;
        }
        j += tile_cols;
    }
}

/// Dispatches one tile to its monomorphised kernel.
#[allow(clippy::too_many_arguments)]
unsafe fn tile(
    g: usize,
    nr: usize,
    k: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    acc: bool,
) {
    macro_rules! go {
        ($g:literal, $n:literal) => {{
            #[cfg(target_arch = "x86_64")]
            avx2_tile::<$g, $n>(k, a, b, c, ldc, rows, acc);
        }};
    }
    match (g, nr) {
        (3, 3) => go!(3, 3),
        (3, 2) => go!(3, 2),
        (3, _) => go!(3, 1),
        (2, 6) => go!(2, 6),
        (2, 5) => go!(2, 5),
        (2, 4) => go!(2, 4),
        (2, 3) => go!(2, 3),
        (2, 2) => go!(2, 2),
        (2, _) => go!(2, 1),
        (_, 12) => go!(1, 12),
        (_, 11) => go!(1, 11),
        (_, 10) => go!(1, 10),
        (_, 9) => go!(1, 9),
        (_, 8) => go!(1, 8),
        (_, 7) => go!(1, 7),
        (_, 6) => go!(1, 6),
        (_, 5) => go!(1, 5),
        (_, 4) => go!(1, 4),
        (_, 3) => go!(1, 3),
        (_, 2) => go!(1, 2),
        _ => go!(1, 1),
    }
}

/// `G` groups of 8 rows of packed Aᵀ (`a` at the first group, groups `8·K` apart)
/// times `N` rows of B (`K` apart); writes the first `rows` rows of the tile of C.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
// The accumulators are indexed [group][column] inside the k loop; iterators over
// both axes would hide that the loads are hoisted out of the inner loop.
#[allow(clippy::needless_range_loop)]
unsafe fn avx2_tile<const G: usize, const N: usize>(
    k: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    acc: bool,
) {
    use std::arch::x86_64::*;
    let mut q0 = 0;
    while q0 < k {
        let kc = KC.min(k - q0);
        let mut s = [[_mm256_setzero_ps(); N]; G];
        for p in q0..q0 + kc {
            let mut av = [_mm256_setzero_ps(); G];
            for (g, v) in av.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(a.add(g * k * LANES + p * LANES));
            }
            for j in 0..N {
                let bv = _mm256_broadcast_ss(&*b.add(j * k + p));
                for g in 0..G {
                    s[g][j] = _mm256_fmadd_ps(av[g], bv, s[g][j]);
                }
            }
        }
        for (g, row) in s.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let mut lanes = [0.0f32; LANES];
                _mm256_storeu_ps(lanes.as_mut_ptr(), *v);
                for (l, &x) in lanes.iter().enumerate() {
                    let i = g * LANES + l;
                    if i < rows {
                        let cp = c.add(i * ldc + j);
                        *cp = if q0 == 0 && !acc { x + 0.0 } else { *cp + x };
                    }
                }
            }
        }
        q0 += kc;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::gemm::{gemm_naive, gemm_with, Split, Transpose};
    use crate::tensor::SeededRng;

    use crate::tensor::gemm::test_util::{bits, pool};

    #[test]
    fn matches_naive_on_every_edge_tile() {
        if !available() {
            eprintln!("small-M kernel not used on this CPU; skipping");
            return;
        }
        for m in [1, 2, 7, 8, 9, 15, 16, 17, 20, 24, 25, 33, 40, 64] {
            for n in [1, 2, 4, 5, 6, 7, 11, 12, 13, 25] {
                for k in [1, 7, 8, 9, 33, 257, 600] {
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
    fn small_m_matches_matrixmultiply_bit_for_bit() {
        if !available() {
            eprintln!("small-M kernel not used on this CPU; skipping");
            return;
        }
        let mm = Split {
            small_m: 0,
            packed: false,
            ..Split::DEFAULT
        };
        for (m, k, n) in [
            (1, 9, 5),
            (20, 512, 301),
            (13, 1024, 70),
            (64, 700, 33),
            (3, 256, 8),
            (24, 300, 29),
            (40, 256, 50),
            (17, 64, 13),
            (6, 129, 23),
        ] {
            let mut rng = SeededRng::new((m + k + n) as u64);
            let a = rng.normal_vec(m * k);
            let b = rng.normal_vec(n * k);
            let c0 = rng.normal_vec(m * n);
            for acc in [false, true] {
                let (mut x, mut y) = (c0.clone(), c0.clone());
                pool(2).install(|| {
                    gemm_small_m_nt(m, k, n, &a, &b, &mut x, acc, true);
                    gemm_with(
                        &mm,
                        m,
                        k,
                        n,
                        &a,
                        Transpose::N,
                        &b,
                        Transpose::T,
                        &mut y,
                        acc,
                    );
                });
                assert_eq!(bits(&x), bits(&y), "{m}x{k}x{n} acc={acc}");
            }
        }
    }

    #[test]
    fn bits_do_not_depend_on_threads_or_row_count() {
        if !available() {
            eprintln!("small-M kernel not used on this CPU; skipping");
            return;
        }
        let (m, k, n) = (20, 517, 301);
        let mut rng = SeededRng::new(9);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(n * k);
        let run = |threads: usize, rows: usize| {
            let mut c = vec![0.0; rows * n];
            pool(threads).install(|| gemm_small_m_nt(rows, k, n, &a, &b, &mut c, false, true));
            bits(&c)
        };
        let one = run(1, m);
        assert_eq!(one, run(2, m));
        assert_eq!(one, run(3, m));
        // The first 7 rows alone (other edge tiles) give the same bits as in the full call.
        assert_eq!(&one[..7 * n], &run(2, 7)[..]);
    }
}
