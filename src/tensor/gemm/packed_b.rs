//! `C[M,N] (+)= A[M,K] · Wᵀ` for few rows M with the weight `W` `[N, K]` packed once
//! ahead: the inference path of a Linear layer that is applied to the same handful of
//! rows many times (a diffusion sampler runs every weight S times per window).
//!
//! Why a third kernel: [`super::small_m`] reads `W` in place, so its vectors run over
//! rows of A (8 lanes) and it broadcasts one weight per multiply-add group. For M = 20
//! rows that wastes 4 of every 24 lanes, reads `W` through 3–12 interleaved row streams,
//! and is bound by the broadcasts. Packing `W` once into panels of [`NR`] = 16 output
//! columns laid out k-major (`panel[p][l] = W[16·j + l][p]`) lets the vectors run over
//! output columns instead: a tile of R ≤ 6 rows keeps 2·R accumulators, loads two
//! vectors of the panel and broadcasts R values of A per k, and every panel is read
//! once per call, front to back, which the hardware prefetcher streams well.
//!
//! Bits: every element is computed exactly as matrixmultiply's AVX2+FMA kernel and
//! [`super::small_m`] compute it: within each block of [`KC`] = 256 values of k one
//! fused multiply-add chain in increasing k from zero; the first block stored as
//! `s + 0` (or added to C when accumulating), each later block added to C. So a row's
//! result depends neither on the row count, nor on the thread count, nor on whether
//! its weight was packed (`packed_matches_small_m_bit_for_bit` checks it).

use super::SendPtr;
use rayon::prelude::*;

/// matrixmultiply's k-block for f32 (`archparam::S_KC`); see the module doc.
const KC: usize = 256;
/// Output columns per panel (two 8-lane vectors).
pub const NR: usize = 16;
/// Most rows of A per tile: 2·6 accumulators, 2 panel vectors and one broadcast fill
/// 15 of the 16 vector registers.
const MR: usize = 6;

/// A weight `W` `[N, K]` (row-major, a Linear's `[out, in]`) in panels of [`NR`]
/// output columns, k-major within a panel, zero past column N, laid out block of k by
/// block of k ([`KC`] values each).
pub struct PackedWeight {
    n: usize,
    k: usize,
    panels: Vec<f32>,
}

impl PackedWeight {
    /// Packs `w` (`n·k` values, `[N, K]` row-major).
    pub fn pack(w: &[f32], n: usize, k: usize) -> PackedWeight {
        assert_eq!(
            w.len(),
            n * k,
            "PackedWeight::pack: {} values for a [{n}, {k}] weight",
            w.len()
        );
        let np = n.div_ceil(NR);
        let mut panels = vec![0.0f32; np * k * NR];
        let pw = PackedWeight {
            n,
            k,
            panels: Vec::new(),
        };
        for (j, row) in w.chunks_exact(k.max(1)).enumerate().take(n) {
            let (pj, l) = (j / NR, j % NR);
            for (q0, block) in row.chunks(KC).enumerate().map(|(b, r)| (b * KC, r)) {
                let at = pw.offset(pj, q0);
                for (p, &v) in block.iter().enumerate() {
                    panels[at + p * NR + l] = v;
                }
            }
        }
        PackedWeight { panels, ..pw }
    }

    /// Where panel `pj`'s k block starting at `q0` begins. The k blocks are outermost,
    /// so one block of every panel lies in one run of memory that a product reads front
    /// to back (the hardware prefetcher follows it): `[k block][panel][p][16]`.
    fn offset(&self, pj: usize, q0: usize) -> usize {
        let np = self.n.div_ceil(NR);
        let kc = KC.min(self.k - q0);
        q0 * np * NR + pj * kc * NR
    }

    /// Output columns N.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Inner dimension K.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.panels.len() * 4
    }
}

/// Whether this CPU runs the kernel whose bits this path reproduces (as for
/// [`super::small_m`]).
pub fn available() -> bool {
    super::small_m::available()
}

/// `C[M, cols] = A·W[j0..j0+cols]ᵀ` (or `C +=` when `accumulate`): A `[M, K]` and C
/// `[M, cols]` row-major, `w` packed, `j0` a multiple of [`NR`]. Panels are cut into one
/// band per thread when `split`. Only call where [`available`] holds.
#[allow(clippy::too_many_arguments)]
pub fn gemm_packed_nt(
    m: usize,
    a: &[f32],
    w: &PackedWeight,
    j0: usize,
    cols: usize,
    c: &mut [f32],
    accumulate: bool,
    split: bool,
) {
    let k = w.k;
    assert!(available(), "gemm_packed_nt: needs AVX2+FMA");
    assert!(
        j0.is_multiple_of(NR) && j0 + cols <= w.n && a.len() >= m * k && c.len() >= m * cols,
        "gemm_packed_nt: columns {j0}..{} of a [{}, {k}] weight, A of {} values for {m} rows, C of {}",
        j0 + cols,
        w.n,
        a.len(),
        c.len()
    );
    if m == 0 || cols == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c[..m * cols].fill(0.0);
        }
        return;
    }
    let panels = cols.div_ceil(NR);
    let threads = rayon::current_num_threads();
    let c_ptr = SendPtr(c.as_mut_ptr());
    let first = j0 / NR;
    if !split || threads <= 1 || panels < 2 {
        // SAFETY: the m rows of C hold `cols` columns; AVX2+FMA asserted above.
        unsafe { run(m, k, a, w, first, 0, cols, cols, c_ptr, accumulate) };
        return;
    }
    let per = panels.div_ceil(threads);
    (0..panels.div_ceil(per)).into_par_iter().for_each(|band| {
        let (q0, q1) = (band * per, ((band + 1) * per).min(panels));
        let (c0, c1) = (q0 * NR, (q1 * NR).min(cols));
        // SAFETY: each band writes its own columns [c0, c1) of C.
        unsafe { run(m, k, a, w, first + q0, c0, c1 - c0, cols, c_ptr, accumulate) };
    });
}

/// Columns `c0..c0+cols` of C (`ldc` wide) from panels `panel0..` of `w`. The k blocks
/// go outermost, as in the packed layout, and a panel's block (16·256 values, 16 KiB)
/// stays in L1 while every row tile passes over it. Safety: C holds those columns of `m` rows, nobody else writes
/// them meanwhile, and the CPU has AVX2+FMA.
#[allow(clippy::too_many_arguments)]
unsafe fn run(
    m: usize,
    k: usize,
    a: &[f32],
    w: &PackedWeight,
    panel0: usize,
    c0: usize,
    cols: usize,
    ldc: usize,
    c: SendPtr,
    acc: bool,
) {
    // Equal tiles of at most MR rows (20 rows: 4 × 5), so no tile is a thin remainder.
    let tiles = m.div_ceil(MR);
    let rows_per = m.div_ceil(tiles);
    let mut q0 = 0;
    while q0 < k {
        let kc = KC.min(k - q0);
        let first = q0 == 0 && !acc;
        for pj in 0..cols.div_ceil(NR) {
            let panel = w.panels.as_ptr().add(w.offset(panel0 + pj, q0));
            let width = NR.min(cols - pj * NR);
            let mut i = 0;
            while i < m {
                let r = rows_per.min(m - i);
                let ap = a.as_ptr().add(i * k + q0);
                let cp = c.get().add(i * ldc + c0 + pj * NR);
                tile(r, kc, k, ap, panel, cp, ldc, width, first);
                i += r;
            }
        }
        q0 += kc;
    }
}

/// Dispatches a tile of `r` rows to its monomorphised kernel.
#[allow(clippy::too_many_arguments)]
unsafe fn tile(
    r: usize,
    kc: usize,
    lda: usize,
    a: *const f32,
    panel: *const f32,
    c: *mut f32,
    ldc: usize,
    width: usize,
    first: bool,
) {
    macro_rules! go {
        ($r:literal) => {{
            #[cfg(target_arch = "x86_64")]
            avx2_tile::<$r>(kc, lda, a, panel, c, ldc, width, first);
        }};
    }
    match r {
        6 => go!(6),
        5 => go!(5),
        4 => go!(4),
        3 => go!(3),
        2 => go!(2),
        _ => go!(1),
    }
}

/// `R` rows of A (`lda` apart) times one panel block of `kc` values of k; adds the
/// block's sums into the first `width` columns of the tile of C (or stores them,
/// `s + 0`, when `first`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
// The accumulators are indexed [row][half] inside the k loop; iterators would hide
// that the panel loads are hoisted out of the row loop.
#[allow(clippy::needless_range_loop, clippy::too_many_arguments)]
unsafe fn avx2_tile<const R: usize>(
    kc: usize,
    lda: usize,
    a: *const f32,
    panel: *const f32,
    c: *mut f32,
    ldc: usize,
    width: usize,
    first: bool,
) {
    use std::arch::x86_64::*;
    let mut s = [[_mm256_setzero_ps(); 2]; R];
    for p in 0..kc {
        let b0 = _mm256_loadu_ps(panel.add(p * NR));
        let b1 = _mm256_loadu_ps(panel.add(p * NR + 8));
        for r in 0..R {
            let av = _mm256_broadcast_ss(&*a.add(r * lda + p));
            s[r][0] = _mm256_fmadd_ps(av, b0, s[r][0]);
            s[r][1] = _mm256_fmadd_ps(av, b1, s[r][1]);
        }
    }
    for (r, halves) in s.iter().enumerate() {
        let mut lanes = [0.0f32; NR];
        _mm256_storeu_ps(lanes.as_mut_ptr(), halves[0]);
        _mm256_storeu_ps(lanes.as_mut_ptr().add(8), halves[1]);
        let row = c.add(r * ldc);
        for (j, &x) in lanes.iter().enumerate().take(width) {
            let cp = row.add(j);
            *cp = if first { x + 0.0 } else { *cp + x };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::gemm::test_util::{bits, pool};
    use crate::tensor::gemm::{gemm_with, Split, Transpose};
    use crate::tensor::SeededRng;

    #[test]
    fn packed_matches_small_m_bit_for_bit() {
        if !available() {
            eprintln!("packed kernel not used on this CPU; skipping");
            return;
        }
        for (m, k, n) in [
            (1, 9, 5),
            (20, 512, 301),
            (13, 1024, 70),
            (64, 700, 33),
            (3, 256, 8),
            (7, 257, 16),
            (40, 128, 48),
            (6, 1, 17),
        ] {
            let mut rng = SeededRng::new((m * 7 + k + n) as u64);
            let a = rng.normal_vec(m * k);
            let w = rng.normal_vec(n * k);
            let c0 = rng.normal_vec(m * n);
            let packed = PackedWeight::pack(&w, n, k);
            for acc in [false, true] {
                let (mut x, mut y) = (c0.clone(), c0.clone());
                for threads in [1, 2, 3] {
                    let mut z = c0.clone();
                    pool(threads)
                        .install(|| gemm_packed_nt(m, &a, &packed, 0, n, &mut z, acc, true));
                    if threads == 1 {
                        x = z;
                    } else {
                        assert_eq!(
                            bits(&x),
                            bits(&z),
                            "{m}x{k}x{n} acc={acc} threads={threads}"
                        );
                    }
                }
                pool(2).install(|| {
                    gemm_with(
                        &Split::DEFAULT,
                        m,
                        k,
                        n,
                        &a,
                        Transpose::N,
                        &w,
                        Transpose::T,
                        &mut y,
                        acc,
                    )
                });
                assert_eq!(bits(&x), bits(&y), "{m}x{k}x{n} acc={acc}");
            }
        }
    }

    #[test]
    fn a_range_of_panels_gives_those_columns() {
        if !available() {
            return;
        }
        let (m, k, n) = (5, 300, 80);
        let mut rng = SeededRng::new(3);
        let a = rng.normal_vec(m * k);
        let w = rng.normal_vec(n * k);
        let packed = PackedWeight::pack(&w, n, k);
        let mut full = vec![0.0; m * n];
        gemm_packed_nt(m, &a, &packed, 0, n, &mut full, false, false);
        // Columns 32..69 alone (a part of the weight, as attention's q of a packed qkv).
        let mut part = vec![0.0; m * 37];
        gemm_packed_nt(m, &a, &packed, 32, 37, &mut part, false, true);
        for i in 0..m {
            assert_eq!(
                bits(&full[i * n + 32..i * n + 69]),
                bits(&part[i * 37..(i + 1) * 37])
            );
        }
        // And the naive product within rounding.
        let mut naive = vec![0.0; m * n];
        crate::tensor::gemm::gemm_naive(
            m,
            k,
            n,
            &a,
            Transpose::N,
            &w,
            Transpose::T,
            &mut naive,
            false,
        );
        for (x, y) in full.iter().zip(&naive) {
            assert!((x - y).abs() < 1e-3, "{x} vs {y}");
        }
    }
}
