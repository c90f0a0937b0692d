//! Packed copies of the weights that inference applies to a few rows again and again,
//! for [`crate::tensor::gemm::packed_b`]: a diffusion sampler runs every denoiser weight
//! S = 10 times per window on the same 20 rows, and packing a weight once (a pass over
//! it) makes each of those products about a third faster.
//!
//! The cache is process-wide and keyed by the weight's [`Var::id`]. A weight is packed
//! on its second use without gradients, so a weight met once (a projection computed
//! once per window) costs nothing extra. Each entry keeps a [`Weak`] reference to the
//! value it was packed from: an in-place update ([`Var::update`], as the optimiser
//! makes) goes through `Arc::make_mut`, which disassociates weak references when it
//! does not copy, so a changed weight never matches its old packing. Entries of weights
//! that no longer exist are dropped whenever a new weight is recorded.
//!
//! A packed product gives the same bits as the unpacked one (see `packed_b.rs`), so the
//! cache changes speed and memory only: at most one packed copy per live weight (about
//! the model's size again while a sampler runs).

use super::Var;
use crate::tensor::gemm::packed_b::{self, gemm_packed_nt, PackedWeight, NR};
use crate::tensor::gemm::Split;
use crate::tensor::Tensor;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, Weak};

/// Most rows for which the packed kernel is used (beyond, GEMMs pack their operands
/// anyway and matrixmultiply is as fast); the small-M bound of [`Split::DEFAULT`].
const MAX_ROWS: usize = Split::DEFAULT.small_m;

/// One weight's cache entry.
struct Entry {
    /// The value the entry describes (dead or different once the weight changed).
    source: Weak<Tensor>,
    packed: Option<Arc<PackedWeight>>,
}

static CACHE: Mutex<Option<HashMap<u64, Entry>>> = Mutex::new(None);

/// The packed form of `w` (whose current value is `value`, `[N, K]`) when it has been
/// used before without change, packing it now on its second use; `None` on the first
/// use, and where the packed kernel does not run on this CPU.
fn packed(w: &Var, value: &Arc<Tensor>) -> Option<Arc<PackedWeight>> {
    if !packed_b::available() || value.rank() != 2 {
        return None;
    }
    let mut guard = CACHE.lock().unwrap_or_else(|e| e.into_inner());
    let map = guard.get_or_insert_with(HashMap::new);
    let current = |e: &Entry| e.source.upgrade().is_some_and(|s| Arc::ptr_eq(&s, value));
    match map.get_mut(&w.id()) {
        Some(e) if current(e) => {
            if e.packed.is_none() {
                let (n, k) = (value.shape()[0], value.shape()[1]);
                e.packed = Some(Arc::new(PackedWeight::pack(value.data(), n, k)));
            }
            e.packed.clone()
        }
        _ => {
            map.retain(|_, e| e.source.strong_count() > 0);
            map.insert(
                w.id(),
                Entry {
                    source: Arc::downgrade(value),
                    packed: None,
                },
            );
            None
        }
    }
}

/// `y[rows, cols] (+)= x[rows, K] · W[j0..j0+cols]ᵀ` through the packed kernel, for `w`
/// `[N, K]` with value `value`, when it applies: few rows, a weight seen before, and
/// `j0` and `cols` on panel boundaries (or `cols` reaching the end). Returns whether it
/// ran; the caller runs the plain GEMM otherwise. Inference only: the caller records
/// nothing for the backward.
#[allow(clippy::too_many_arguments)]
pub(crate) fn try_linear_rows(
    rows: usize,
    x: &[f32],
    w: &Var,
    value: &Arc<Tensor>,
    j0: usize,
    cols: usize,
    y: &mut [f32],
    accumulate: bool,
) -> bool {
    let n = value.shape()[0];
    let aligned = j0.is_multiple_of(NR) && (cols.is_multiple_of(NR) || j0 + cols == n);
    if rows == 0 || rows > MAX_ROWS || !aligned {
        return false;
    }
    let Some(p) = packed(w, value) else {
        return false;
    };
    let split = rayon::current_num_threads() > 1 && rows * cols * p.k() >= Split::DEFAULT.min_macs;
    gemm_packed_nt(rows, x, &p, j0, cols, y, accumulate, split);
    true
}

/// Entries and bytes of packed weights held (for tests and diagnostics).
pub fn cache_size() -> (usize, usize) {
    let guard = CACHE.lock().unwrap_or_else(|e| e.into_inner());
    guard.as_ref().map_or((0, 0), |m| {
        let live = m.values().filter_map(|e| e.packed.as_ref());
        live.fold((0, 0), |(n, b), p| (n + 1, b + p.bytes()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::no_grad;
    use crate::tensor::gemm::test_util::bits;

    #[test]
    fn packed_linear_gives_the_same_bits_and_follows_updates() {
        if !packed_b::available() {
            return;
        }
        let w = Var::param(Tensor::randn(&[48, 40], 1));
        let b = Var::param(Tensor::randn(&[48], 2));
        let x = Var::constant(Tensor::randn(&[20, 40], 3));
        // With gradients on, the plain path runs and records the op.
        let plain = x.linear(&w, Some(&b)).value();
        crate::autograd::clear_tape();
        let first = no_grad(|| x.linear(&w, Some(&b))).value();
        let second = no_grad(|| x.linear(&w, Some(&b))).value();
        assert_eq!(bits(plain.data()), bits(first.data()));
        assert_eq!(bits(plain.data()), bits(second.data()));
        let value = w.value();
        assert!(packed(&w, &value).is_some(), "packed on the second use");
        drop(value);
        // An in-place update must not be served from the old packing.
        w.update(|t| t.data_mut()[5 * 40 + 7] += 1.0);
        let after = no_grad(|| {
            x.linear(&w, Some(&b));
            x.linear(&w, Some(&b))
        })
        .value();
        let want = x.linear(&w, Some(&b)).value();
        crate::autograd::clear_tape();
        assert_ne!(bits(after.data()), bits(second.data()));
        assert_eq!(bits(after.data()), bits(want.data()));
    }
}
