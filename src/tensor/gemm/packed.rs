//! `C[M,N] (+)= op(A)·op(B)` for large operands: a packed AVX2+FMA GEMM with a
//! 6×16 micro-kernel, giving the same bits as matrixmultiply's 8×8 kernel.
//!
//! Why: matrixmultiply's AVX2 micro-kernel keeps an 8×8 tile of C in 8 registers
//! and spends a permute per FMA pair, which caps it near 80 % of the FMA peak (82–84
//! of 102 GFLOP/s on one Zen 3 core). A 6×16 tile (the BLIS/MKL shape) keeps 12
//! accumulators, and each step of k costs 2 vector loads of B and 6 broadcasts of A
//! for 12 FMAs, enough to hide the FMA latency on both pipes: 97 GFLOP/s on data in
//! L1, 90 on a whole 1024³ product.
//!
//! Blocking (BLIS's loop order): C is cut into [`NC`]-column slabs; for each slab,
//! k is cut into blocks of [`KC`] = 256; for each k block the slab of B is packed
//! once into 16-column panels (`[kc][16]`, zero past the last column, one panel is
//! 16 KiB and stays in L1 while it is used), then M is cut into [`MC`]-row blocks
//! whose A is packed into 6-row panels (`[kc][6]`, zero past the last row, the
//! whole block sits in L2), and the micro-kernel runs every 6×16 tile of the
//! block, B panel outer so that one B panel meets every A panel of the block.
//! Tiles on the bottom and right edges of C run the same kernel cut to the rows
//! and 8-column halves that exist. Packing absorbs the four transpose layouts, so
//! one kernel serves them all. (MC = 144, 192 and 240 measured alike.)
//!
//! Bits: matrixmultiply (AVX2+FMA, no AVX-512) computes every element of C the same
//! way whatever its place in the tile: within each block of 256 values of k (in
//! increasing order, from k = 0), one fused multiply-add chain in increasing k
//! starting from +0; then the first block is written as `ab + 0` (its epilogue is
//! `fma(α=1, ab, β·c)` with `β·c` replaced by +0 when β = 0) or `c + ab` when
//! accumulating, and each later block (β = 1) adds `c + ab`. Its edge tiles (rows
//! past the last multiple of 8 of the call's M, or columns past that of N) go
//! through a buffer and are written `c + (ab + 0)` instead, which differs from
//! `c + ab` only when both are -0; this kernel reproduces that too. The k blocks are
//! the same 256-blocks in the same order, each element's FMA chain is the same
//! (the product is commutative and fused, so broadcasting A instead of B changes
//! nothing), and the zero padding only feeds lanes that are never stored. Only NaN
//! payloads may differ (which NaN operand propagates). The path is used only where
//! matrixmultiply runs that kernel (AVX2+FMA without AVX-512, as
//! [`super::small_m`]); `packed_matches_matrixmultiply_bit_for_bit` checks it.

use std::cell::RefCell;
use std::thread::LocalKey;

mod pack;
use pack::pack_block;

/// matrixmultiply's k-block for f32 (`archparam::S_KC`); the bits depend on it.
const KC: usize = 256;
/// Rows of C per micro-tile (one broadcast of A each).
const MR: usize = 6;
/// Columns of C per micro-tile (two 8-lane vectors).
const NR: usize = 16;
/// Rows of A packed per block: `MC·KC·4` bytes = 144 KiB, in L2 with room for C.
const MC: usize = 144;
/// Columns of B packed per slab: `KC·NC·4` bytes = 4 MiB, in L3.
const NC: usize = 4096;
/// Floats past a packing buffer's end that [`pack`] may overwrite (with zeros).
const PACK_SLACK: usize = 8;
/// Alignment of the packing buffers: one cache line, so a 16-float row of a B panel
/// never straddles two lines.
const ALIGN_FLOATS: usize = 16;

/// Operand description: base pointer and the strides of the logical matrix.
#[derive(Clone, Copy)]
pub(super) struct Operand {
    /// The logical element (0, 0).
    pub ptr: *const f32,
    /// Step between logical rows.
    pub rs: isize,
    /// Step between logical columns.
    pub cs: isize,
}

/// One call's operands: `C[M,N] (+)= A[M,K]·B[K,N]`, C row-major with row stride `ldc`.
#[derive(Clone, Copy)]
struct Problem {
    m: usize,
    k: usize,
    n: usize,
    a: Operand,
    b: Operand,
    accumulate: bool,
    c: *mut f32,
    ldc: usize,
}

impl Problem {
    /// Floats of one packed A block.
    fn a_len(&self) -> usize {
        MC.min(self.m).div_ceil(MR) * MR * KC.min(self.k)
    }

    /// Floats of one packed B slab.
    fn b_len(&self) -> usize {
        NC.min(self.n).div_ceil(NR) * NR * KC.min(self.k)
    }
}

thread_local! {
    /// Packing buffers reused across calls on this thread: fresh ones of a few MiB
    /// would be page-faulted in on every call. A and B apart, as [`rows`] takes
    /// A's while B's is held.
    static A_BUF: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    static B_BUF: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on a 64-byte aligned buffer of `len` floats taken from `cell`, or on a
/// fresh one should `cell` be in use (nothing here calls back into a GEMM, so that
/// is not expected).
fn with_buffer<R>(
    cell: &'static LocalKey<RefCell<Vec<f32>>>,
    len: usize,
    f: impl FnOnce(*mut f32) -> R,
) -> R {
    cell.with(|cell| {
        let mut fresh = Vec::new();
        let mut held = cell.try_borrow_mut();
        let buf = match held.as_mut() {
            Ok(buf) => &mut **buf,
            Err(_) => &mut fresh,
        };
        if buf.len() < len + ALIGN_FLOATS {
            buf.resize(len + ALIGN_FLOATS, 0.0);
        }
        let base = buf.as_mut_ptr();
        // SAFETY: the offset is below ALIGN_FLOATS, so `len` floats remain after it.
        f(unsafe { base.add(base.align_offset(ALIGN_FLOATS * 4)) })
    })
}

/// `C[M,N] = A·B` (or `C += A·B` when `accumulate`) for logical `A[M,K]` and
/// `B[K,N]`, C row-major with row stride `ldc`, on the calling thread. `m, k, n > 0`.
///
/// Safety: the operands must be valid for their strides over `[M,K]` and `[K,N]`,
/// `c` for `[M, ldc]` with `n <= ldc`, nothing else may write C meanwhile, and
/// the CPU must have AVX2 and FMA ([`super::small_m::available`]).
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn gemm_packed(
    m: usize,
    k: usize,
    n: usize,
    a: Operand,
    b: Operand,
    accumulate: bool,
    c: *mut f32,
    ldc: usize,
) {
    debug_assert!(m > 0 && k > 0 && n > 0 && n <= ldc);
    let p = Problem {
        m,
        k,
        n,
        a,
        b,
        accumulate,
        c,
        ldc,
    };
    with_buffer(&B_BUF, p.b_len(), |bp| {
        for_each_block(&p, |jc, nc, pc, kc| {
            // SAFETY: the buffer holds a slab; the caller's guarantees cover the rest.
            unsafe {
                pack_b(&p, bp, jc, pc, kc, 0, nc);
                rows(&p, bp, jc, nc, pc, kc, 0, m);
            }
        })
    });
}

/// Calls `f(jc, nc, pc, kc)` for every slab of [`NC`] columns and, inside it,
/// every block of [`KC`] values of k, in increasing k (the order the bits need).
fn for_each_block(p: &Problem, mut f: impl FnMut(usize, usize, usize, usize)) {
    for jc in (0..p.n).step_by(NC) {
        for pc in (0..p.k).step_by(KC) {
            f(jc, NC.min(p.n - jc), pc, KC.min(p.k - pc));
        }
    }
}

/// Packs columns `jc + j0 .. jc + j1` of B's k block `pc .. pc + kc` into their
/// panels of the slab buffer `bp` (`j0` a multiple of [`NR`]). Safety: as for
/// [`gemm_packed`], and `bp` holds the slab.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn pack_b(p: &Problem, bp: *mut f32, jc: usize, pc: usize, kc: usize, j0: usize, j1: usize) {
    let b = p.b;
    let src = b.ptr.offset(pc as isize * b.rs + (jc + j0) as isize * b.cs);
    pack_block::<NR>(bp.add(j0 / NR * kc * NR), src, b.cs, b.rs, j1 - j0, kc);
}

/// Rows `i0 .. i1` of the slab's columns for one k block: packs A block by block
/// (into this thread's buffer) and runs the micro-kernel on every tile, B panel
/// outer. Safety: as for [`pack_b`], B packed, and rows `i0 .. i1` of C are this
/// caller's alone.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows(
    p: &Problem,
    bp: *const f32,
    jc: usize,
    nc: usize,
    pc: usize,
    kc: usize,
    i0: usize,
    i1: usize,
) {
    // matrixmultiply's edge tiles start at the last multiple of its 8×8 tile of
    // the whole call (band edges are multiples of 8, so bands do not move them).
    let (m8, n8) = (p.m / 8 * 8, p.n / 8 * 8);
    let store = pc == 0 && !p.accumulate;
    let a = p.a;
    let c = p.c;
    with_buffer(&A_BUF, p.a_len() + PACK_SLACK, |ap| {
        for ic in (i0..i1).step_by(MC) {
            let mc = MC.min(i1 - ic);
            let src = a.ptr.offset(ic as isize * a.rs + pc as isize * a.cs);
            // SAFETY (this block): the buffer holds one A block; tiles stay inside C.
            unsafe {
                pack_block::<MR>(ap, src, a.rs, a.cs, mc, kc);
                for (jp, j) in (jc..jc + nc).step_by(NR).enumerate() {
                    for (ip, i) in (ic..ic + mc).step_by(MR).enumerate() {
                        let edge = Edge {
                            rows: MR.min(i1 - i),
                            cols: NR.min(p.n - j),
                            full_rows: m8.saturating_sub(i),
                            full_cols: n8.saturating_sub(j),
                        };
                        tile(
                            kc,
                            ap.add(ip * kc * MR),
                            bp.add(jp * kc * NR),
                            c.add(i * p.ldc + j),
                            p.ldc,
                            store,
                            &edge,
                        );
                    }
                }
            }
        }
    });
}

/// Where a tile meets the edge of C and of matrixmultiply's full 8×8 tiles, counted
/// from the tile's first row and column.
struct Edge {
    /// Rows of the tile inside C (≤ [`MR`]).
    rows: usize,
    /// Columns of the tile inside C (≤ [`NR`]).
    cols: usize,
    /// Rows from the tile's first on which matrixmultiply's tile is still full.
    full_rows: usize,
    /// Columns likewise.
    full_cols: usize,
}

/// One tile of C: the full 6×16 kernel, or on the edges of C a narrower one that
/// computes only the rows (and 8-column halves) that exist, so a ragged edge does
/// not cost a whole tile (at M = 32, a sixth row of tiles with 2 real rows cost 12 %).
///
/// Safety: as for [`kernel`].
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    store: bool,
    edge: &Edge,
) {
    macro_rules! go {
        ($r:literal, $h:literal) => {
            kernel::<$r, $h>(kc, a, b, c, ldc, store, edge)
        };
    }
    match (edge.rows, edge.cols > 8) {
        (6, true) => go!(6, 2),
        (5, true) => go!(5, 2),
        (4, true) => go!(4, 2),
        (3, true) => go!(3, 2),
        (2, true) => go!(2, 2),
        (_, true) => go!(1, 2),
        (6, false) => go!(6, 1),
        (5, false) => go!(5, 1),
        (4, false) => go!(4, 1),
        (3, false) => go!(3, 1),
        (2, false) => go!(2, 1),
        (_, false) => go!(1, 1),
    }
}

/// The first `R` rows and `8·H` columns of a 6×16 tile: `kc` steps of k over a
/// packed A panel (`[kc][6]`) and B panel (`[kc][16]`, 64-byte aligned), then
/// written to C at `c` (row stride `ldc`): stored as `ab + 0` when `store`, else
/// added.
///
/// Safety: the panels hold `kc` steps, `c` is valid for the tile's `edge.rows ×
/// edge.cols` part (at most `R × 8·H`), and the CPU has AVX2 and FMA.
#[inline]
#[target_feature(enable = "avx2,fma")]
// The accumulators are indexed [row][half] inside the k loop, with the B loads
// hoisted out of the row loop; iterators would hide that.
#[allow(clippy::needless_range_loop)]
unsafe fn kernel<const R: usize, const H: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    store: bool,
    edge: &Edge,
) {
    use std::arch::x86_64::*;
    debug_assert!(edge.rows <= R && edge.cols <= 8 * H);
    // C is touched once per k block, long after its lines left the cache; asking
    // for them now overlaps the misses with the FMAs instead of stalling the stores.
    // A 16-float row may straddle two lines.
    for r in 0..edge.rows {
        let row = c.wrapping_add(r * ldc);
        _mm_prefetch::<_MM_HINT_T0>(row as *const i8);
        _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(8 * H - 1) as *const i8);
    }
    let mut s = [[_mm256_setzero_ps(); H]; R];
    for q in 0..kc {
        let mut bv = [_mm256_setzero_ps(); H];
        for (h, v) in bv.iter_mut().enumerate() {
            *v = _mm256_load_ps(b.add(q * NR + 8 * h));
        }
        for r in 0..R {
            let av = _mm256_broadcast_ss(&*a.add(q * MR + r));
            for h in 0..H {
                s[r][h] = _mm256_fmadd_ps(av, bv[h], s[r][h]);
            }
        }
    }
    let inside = edge.rows == R && edge.cols == 8 * H;
    // Adding goes through the scalar path where matrixmultiply's edge tiles are.
    let plain = store || (edge.full_rows >= R && edge.full_cols >= 8 * H);
    if inside && plain {
        let zero = _mm256_setzero_ps();
        for (r, row) in s.iter().enumerate() {
            for (h, v) in row.iter().enumerate() {
                let cp = c.add(r * ldc + h * 8);
                let out = if store {
                    _mm256_add_ps(*v, zero)
                } else {
                    _mm256_add_ps(_mm256_loadu_ps(cp), *v)
                };
                _mm256_storeu_ps(cp, out);
            }
        }
        return;
    }
    let mut buf = [[0.0f32; NR]; MR];
    for (r, row) in s.iter().enumerate() {
        for (h, v) in row.iter().enumerate() {
            _mm256_storeu_ps(buf[r].as_mut_ptr().add(8 * h), *v);
        }
    }
    for (r, vals) in buf.iter().enumerate().take(edge.rows) {
        for (j, &x) in vals.iter().enumerate().take(edge.cols) {
            let cp = c.add(r * ldc + j);
            *cp = if store {
                x + 0.0
            } else if r >= edge.full_rows || j >= edge.full_cols {
                *cp + (x + 0.0)
            } else {
                *cp + x
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::tensor::gemm::small_m::available;
    use crate::tensor::gemm::test_util::{assert_near_naive, bits, pool};
    use crate::tensor::gemm::{gemm_with, operand_strides, Split, Transpose};
    use crate::tensor::SeededRng;

    const LAYOUTS: [(Transpose, Transpose); 4] = [
        (Transpose::N, Transpose::N),
        (Transpose::N, Transpose::T),
        (Transpose::T, Transpose::N),
        (Transpose::T, Transpose::T),
    ];

    /// One call of the chosen kernel on the whole of C, through [`super::super::block`]:
    /// the packed kernel, or plain matrixmultiply (the bits to match).
    #[allow(clippy::too_many_arguments)]
    fn call(
        packed: bool,
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        ta: Transpose,
        b: &[f32],
        tb: Transpose,
        c: &mut [f32],
        acc: bool,
    ) {
        let (rsa, csa) = operand_strides(m, k, ta);
        let (rsb, csb) = operand_strides(k, n, tb);
        let mode = super::super::Mode {
            accumulate: acc,
            packed,
        };
        // SAFETY: the strides describe the buffers, which have the logical sizes; the
        // packed kernel is only asked for where `available()` was checked.
        unsafe { super::super::block(m, k, n, a, rsa, csa, b, rsb, csb, mode, c.as_mut_ptr(), n) };
    }

    /// [`call`] of the packed kernel.
    #[allow(clippy::too_many_arguments)]
    fn packed(
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        ta: Transpose,
        b: &[f32],
        tb: Transpose,
        c: &mut [f32],
        acc: bool,
    ) {
        call(true, m, k, n, a, ta, b, tb, c, acc)
    }

    /// [`call`] of matrixmultiply.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        ta: Transpose,
        b: &[f32],
        tb: Transpose,
        c: &mut [f32],
        acc: bool,
    ) {
        call(false, m, k, n, a, ta, b, tb, c, acc)
    }

    #[test]
    fn packed_matches_matrixmultiply_bit_for_bit() {
        if !available() {
            eprintln!("packed kernel not used on this CPU; skipping");
            return;
        }
        let shapes = [
            (1, 1, 1),
            (1, 300, 37),
            (37, 300, 1),
            (5, 7, 3),
            (6, 256, 16),
            (13, 255, 17),
            (8, 257, 8),
            (45, 513, 50),
            (150, 100, 33),
            (200, 600, 70),
            (7, 1000, 4100),
        ];
        for (m, k, n) in shapes {
            for (ta, tb) in LAYOUTS {
                let mut rng = SeededRng::new((m * 7 + k * 3 + n) as u64);
                let a = rng.normal_vec(m * k);
                let b = rng.normal_vec(k * n);
                let c0 = rng.normal_vec(m * n);
                for acc in [false, true] {
                    let (mut x, mut y) = (c0.clone(), c0.clone());
                    packed(m, k, n, &a, ta, &b, tb, &mut x, acc);
                    reference(m, k, n, &a, ta, &b, tb, &mut y, acc);
                    assert_eq!(bits(&x), bits(&y), "{m}x{k}x{n} {ta:?}{tb:?} acc={acc}");
                }
            }
        }
    }

    #[test]
    fn signed_zeros_match_matrixmultiply() {
        if !available() {
            eprintln!("packed kernel not used on this CPU; skipping");
            return;
        }
        // Products that underflow to -0 make some sums -0; added to a C of -0 that
        // is the one case where matrixmultiply's edge tiles (`c + (ab + 0)`) and full
        // tiles (`c + ab`) differ, and every element here hits one or the other.
        let (m, k, n) = (21, 3, 27);
        let a = vec![-1e-30f32; m * k];
        let b = vec![1e-30f32; k * n];
        let c0 = vec![-0.0f32; m * n];
        let neg_zero = (-0.0f32).to_bits();
        for (ta, tb) in LAYOUTS {
            for acc in [false, true] {
                let (mut x, mut y) = (c0.clone(), c0.clone());
                packed(m, k, n, &a, ta, &b, tb, &mut x, acc);
                reference(m, k, n, &a, ta, &b, tb, &mut y, acc);
                // Both kinds of tile occur: -0 where full, +0 on the edges.
                let negs = y.iter().filter(|v| v.to_bits() == neg_zero).count();
                assert_eq!(
                    negs,
                    if acc { 16 * 24 } else { 0 },
                    "{ta:?}{tb:?} acc={acc}"
                );
                assert_eq!(bits(&x), bits(&y), "{ta:?}{tb:?} acc={acc}");
            }
        }
    }

    #[test]
    fn packed_matches_naive() {
        if !available() {
            eprintln!("packed kernel not used on this CPU; skipping");
            return;
        }
        for (m, k, n) in [
            (1, 1, 1),
            (7, 33, 129),
            (129, 7, 33),
            (33, 300, 7),
            (70, 520, 90),
        ] {
            for (ta, tb) in LAYOUTS {
                for acc in [false, true] {
                    let run =
                        |a: &[f32], b: &[f32], c: &mut [f32]| packed(m, k, n, a, ta, b, tb, c, acc);
                    assert_near_naive("packed", (m, k, n), (ta, tb), acc, run);
                }
            }
        }
    }

    #[test]
    fn gemm_gives_matrixmultiply_bits_at_any_thread_count() {
        if !available() {
            eprintln!("packed kernel not used on this CPU; skipping");
            return;
        }
        let mm = Split {
            packed: false,
            small_m: 0,
            ..Split::DEFAULT
        };
        let fine = Split {
            min_macs: 0,
            align: 8,
            bands_per_thread: 4,
            min_band: 8,
            longer_side: false,
            ..Split::DEFAULT
        };
        // Bands of rows, bands of columns, several k blocks, ragged edges everywhere.
        for (m, k, n) in [
            (301, 530, 90),
            (70, 300, 333),
            (100, 17, 100),
            (40, 1100, 300),
        ] {
            let mut rng = SeededRng::new((m * k + n) as u64);
            let a = rng.normal_vec(m * k);
            let b = rng.normal_vec(k * n);
            let c0 = rng.normal_vec(m * n);
            for (ta, tb) in LAYOUTS {
                for acc in [false, true] {
                    let run = |threads: usize, split: Split| {
                        let mut c = c0.clone();
                        pool(threads)
                            .install(|| gemm_with(&split, m, k, n, &a, ta, &b, tb, &mut c, acc));
                        bits(&c)
                    };
                    let want = run(1, mm);
                    let what = format!("{m}x{k}x{n} {ta:?}{tb:?} acc={acc}");
                    for threads in [1, 2, 3] {
                        assert_eq!(
                            want,
                            run(threads, Split::DEFAULT),
                            "{what} {threads} threads"
                        );
                    }
                    assert_eq!(want, run(3, fine), "{what} fine bands");
                }
            }
        }
    }
}
