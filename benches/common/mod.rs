//! Timing helpers shared by the bench binaries (`mod common;` in each): the thread pool
//! they enter once, wall-time samples, their median and minimum, and the CPU time of all
//! of this process's threads.

// Each bench uses only some of these helpers; the others would warn as unused there.
#![allow(dead_code)]

use std::time::Instant;

/// The rayon pool size from the environment variable `var` (default 2), and that pool.
/// A bench enters it once at the top, so every split GEMM runs on warm workers.
pub fn pool(var: &str) -> (usize, rayon::ThreadPool) {
    // As the `hint` binary does: keep freed blocks for reuse (src/tensor/malloc.rs).
    hint::tensor::malloc::tune_for_reuse();
    let threads = std::env::var(var)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("cannot start the rayon pool");
    (threads, pool)
}

/// The median (upper middle element for an even count) of non-empty `v`.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The smallest sample: the one least disturbed by other processes on a shared machine.
pub fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

/// Wall times in ms of `f` over `reps` runs after `warm` untimed warm-up runs.
pub fn samples_ms(warm: usize, reps: usize, mut f: impl FnMut()) -> Vec<f64> {
    for _ in 0..warm {
        f();
    }
    (0..reps)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect()
}

/// Nanoseconds all threads of this process have run so far: the sum of the first field
/// of `/proc/self/task/*/schedstat` (`None` where those files do not exist). On a shared,
/// busy machine wall time includes waiting for other processes, CPU time does not (it
/// does include rayon workers spinning briefly while they wait for work).
pub fn cpu_ns() -> Option<u64> {
    let mut ns = 0u64;
    for task in std::fs::read_dir("/proc/self/task").ok()? {
        let stat = std::fs::read_to_string(task.ok()?.path().join("schedstat")).ok()?;
        ns += stat.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(ns)
}

/// [`cpu_ns`] in milliseconds.
pub fn cpu_ms() -> Option<f64> {
    cpu_ns().map(|ns| ns as f64 / 1e6)
}
