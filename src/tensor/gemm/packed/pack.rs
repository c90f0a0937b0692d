//! Packing for the kernel of `packed.rs`: lines of A (rows) or of B (columns), one k
//! block at a time, into panels of `W` lines laid out `[kc][W]` with zeros past the
//! last line, whatever the operand's layout. Contiguous lines are copied row by row;
//! lines that run along k are transposed 8×8 in registers.

/// Packs `len` lines of `kc` values into consecutive panels of `W` lines
/// (`dst[panel][kc][W]`, zero past the last line): line `w` starts at `src + w·sw`
/// and steps by `sk` along k. Safety: as for [`pack`], over all the panels.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_block<const W: usize>(
    dst: *mut f32,
    src: *const f32,
    sw: isize,
    sk: isize,
    len: usize,
    kc: usize,
) {
    let full = len / W;
    if sw == 1 && full > 1 {
        // Lines are contiguous (B not transposed, or Aᵀ): walk each k row of the
        // source once, across all panels. Panel by panel would read W floats from
        // every row 4 KiB apart at 1024 columns, a stride the prefetchers miss.
        for q in 0..kc {
            let row = src.offset(q as isize * sk);
            for p in 0..full {
                let from = &*(row.add(p * W) as *const [f32; W]);
                *(dst.add(p * kc * W + q * W) as *mut [f32; W]) = *from;
            }
        }
        if len > full * W {
            let line0 = full * W;
            pack::<W>(
                dst.add(full * kc * W),
                src.add(line0),
                sw,
                sk,
                len - line0,
                kc,
            );
        }
        return;
    }
    for (p, w0) in (0..len).step_by(W).enumerate() {
        let from = src.offset(w0 as isize * sw);
        pack::<W>(dst.add(p * kc * W), from, sw, sk, W.min(len - w0), kc);
    }
}

/// Packs `valid` (≤ `W`) lines of `kc` values into `dst[kc][W]`, zero past `valid`:
/// `dst[q·W + w] = src[w·sw + q·sk]`. Safety: `src` is valid for those offsets and
/// `dst` for `kc·W` floats, plus [`super::PACK_SLACK`] when `W` is not a multiple of 8
/// (zeros may be written there); AVX2+FMA.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn pack<const W: usize>(
    dst: *mut f32,
    src: *const f32,
    sw: isize,
    sk: isize,
    valid: usize,
    kc: usize,
) {
    if valid < W {
        std::ptr::write_bytes(dst, 0, kc * W);
    }
    if sw == 1 && valid == W {
        // Lines are contiguous (B not transposed, or Aᵀ): one fixed-size row copy
        // per k, which compiles to a few vector moves rather than a memcpy call.
        for q in 0..kc {
            let row = &*(src.offset(q as isize * sk) as *const [f32; W]);
            *(dst.add(q * W) as *mut [f32; W]) = *row;
        }
    } else if sw == 1 {
        for q in 0..kc {
            std::ptr::copy_nonoverlapping(src.offset(q as isize * sk), dst.add(q * W), valid);
        }
    } else if sk == 1 {
        // Each line runs along k (A not transposed, or Bᵀ): transpose 8×8 blocks in
        // registers; element by element this took a sixth of the time at 1024³.
        // With W = 6 each 8-lane store runs 2 lanes past its row; those lanes come
        // from the zero rows past `lines`, and land on the next row (or panel, or the
        // [`super::PACK_SLACK`] past the buffer) before it is written, so they cost nothing.
        // A masked store instead made A's packing slower than matrixmultiply's.
        let k8 = kc / 8 * 8;
        for g in (0..valid).step_by(8) {
            let lines = 8.min(valid - g);
            for q0 in (0..k8).step_by(8) {
                let t = transposed8(src.offset(g as isize * sw).add(q0), sw, lines);
                for (q, v) in t.iter().enumerate() {
                    std::arch::x86_64::_mm256_storeu_ps(dst.add((q0 + q) * W + g), *v);
                }
            }
        }
        for w in 0..valid {
            let line = src.offset(w as isize * sw);
            for q in k8..kc {
                *dst.add(q * W + w) = *line.add(q);
            }
        }
    } else {
        for w in 0..valid {
            let line = src.offset(w as isize * sw);
            for q in 0..kc {
                *dst.add(q * W + w) = *line.offset(q as isize * sk);
            }
        }
    }
}

/// The 8×8 block whose row `l < lines` is `src[l·stride ..][..8]` (zero rows past
/// `lines`), transposed: vector `q` holds element `q` of every row. Safety: those
/// rows are readable; AVX2.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn transposed8(
    src: *const f32,
    stride: isize,
    lines: usize,
) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let mut r = [_mm256_setzero_ps(); 8];
    for (l, v) in r.iter_mut().enumerate().take(lines) {
        *v = _mm256_loadu_ps(src.offset(l as isize * stride));
    }
    // Pairs of rows interleaved, then quadruples, then the 128-bit halves swapped.
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}
