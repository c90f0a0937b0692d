//! Allocator settings for the training and generation loops.
//!
//! Every op allocates its output, and most outputs of a training step are large
//! (hundreds of KiB to tens of MiB). glibc serves those from fresh `mmap`s and returns
//! them on `free`, so the next step touches new zeroed pages again: the page faults,
//! page clearing and kernel bookkeeping showed up as about 5–12 % of a training step's
//! samples in `perf`. Raising the mmap threshold and the trim threshold keeps freed
//! blocks in the heap for the next step to reuse. Measured with `hint bench` (CPU time
//! per step, 2 threads): denoiser training `small` 296 → 251 ms, VAE training `small`
//! 108 → 91 ms, encoder layer d=128 16.0 → 15.1 ms; peak resident memory unchanged.

/// Applies the settings above (glibc only; elsewhere a no-op). Call once at the start
/// of a program, before the heavy work; it only changes how much freed memory the
/// allocator keeps, never a result.
pub fn tune_for_reuse() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        /// glibc's `M_TRIM_THRESHOLD`, `M_TOP_PAD` and `M_MMAP_THRESHOLD`.
        const TRIM_THRESHOLD: i32 = -1;
        const TOP_PAD: i32 = -2;
        const MMAP_THRESHOLD: i32 = -3;
        // SAFETY: mallopt only changes allocator tunables; a rejected value is ignored.
        unsafe {
            // 32 MiB is glibc's largest mmap threshold on 64-bit; blocks above it
            // (rare here) are still mapped and unmapped each time.
            mallopt(MMAP_THRESHOLD, 32 << 20);
            mallopt(TRIM_THRESHOLD, 1 << 30);
            mallopt(TOP_PAD, 64 << 20);
        }
    }
}
