//! GEMM throughput over the eight shapes of PERF-BASELINES (NN and NT).
//!
//! Run with `cargo bench --bench gemm` (set `HINT_THREADS` to change the pool
//! size from its default of 2). For each shape it prints the median GFLOP/s of
//! our rayon-split GEMM, that figure as a share of the reference Xeon's
//! 409 GFLOP/s 2-core AVX-512 peak and of this machine's own peak (measured
//! below with an FMA loop), the same split with matrixmultiply in place of the
//! packed kernel (`Split::packed = false`), one plain single-threaded
//! matrixmultiply call on this machine for a side-by-side ratio, and the
//! matrixmultiply+rayon and MKL
//! figures PERF-BASELINES recorded on the reference machine.

mod common;

use hint::tensor::gemm::{gemm, gemm_with, Split, Transpose};
use hint::tensor::SeededRng;
use std::hint::black_box;
use std::time::Instant;

/// `(layout, M, K, N, matrixmultiply + rayon on the reference, MKL on the reference)`.
const SHAPES: [(Transpose, usize, usize, usize, f64, &str); 8] = [
    (Transpose::N, 32, 128, 128, 132.0, "155-165"),
    (Transpose::N, 64, 512, 512, 174.0, "220-245"),
    (Transpose::N, 256, 512, 1024, 223.0, "269-278"),
    (Transpose::N, 1024, 1024, 1024, 262.0, "314-323"),
    (Transpose::T, 32, 128, 128, 120.0, "126-130"),
    (Transpose::T, 64, 512, 512, 163.0, "236-247"),
    (Transpose::T, 256, 512, 1024, 240.0, "236-277"),
    (Transpose::T, 1024, 1024, 1024, 259.0, "221-318"),
];

/// The 2-core fp32 peak PERF-BASELINES measured on the reference Xeon.
const REFERENCE_PEAK: f64 = 409.0;

/// Seconds of CPU time this process has used, all threads together.
fn process_cpu_secs() -> f64 {
    #[repr(C)]
    struct Timespec {
        secs: i64,
        nanos: i64,
    }
    extern "C" {
        fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
    }
    /// Linux's `CLOCK_PROCESS_CPUTIME_ID`.
    const PROCESS_CPUTIME: i32 = 2;
    let mut ts = Timespec { secs: 0, nanos: 0 };
    // SAFETY: clock_gettime writes one timespec to the pointer it is given.
    let rc = unsafe { clock_gettime(PROCESS_CPUTIME, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.secs as f64 + ts.nanos as f64 * 1e-9
}

/// Medians over 15 timed batches of calls of `f` (each batch about 4 ms, so
/// the clock's resolution does not matter): `(wall seconds per call, CPU
/// seconds per call summed over all threads)`.
fn median_secs(mut f: impl FnMut()) -> (f64, f64) {
    f();
    let t0 = Instant::now();
    f();
    let one = t0.elapsed().as_secs_f64().max(1e-7);
    let reps = ((4e-3 / one) as usize).clamp(1, 10_000);
    let mut wall = Vec::new();
    let mut cpu = Vec::new();
    for _ in 0..15 {
        let c = process_cpu_secs();
        let t = Instant::now();
        for _ in 0..reps {
            f();
        }
        wall.push(t.elapsed().as_secs_f64() / reps as f64);
        cpu.push((process_cpu_secs() - c) / reps as f64);
    }
    (common::median(wall), common::median(cpu))
}

/// This machine's fp32 FMA peak over the pool, in GFLOP/s: every worker runs
/// independent chains of 8-lane fused multiply-adds (enough chains to cover
/// the FMA latency on both ports). Returns `(wall figure, figure per CPU
/// second times the thread count)`; the second ignores time the workers lost
/// to other processes, the first does not.
fn fma_peak() -> (f64, f64) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            let threads = rayon::current_num_threads();
            let iters = 20_000_000u64;
            let c = process_cpu_secs();
            let t = Instant::now();
            let sink: f32 = rayon::broadcast(|_| {
                // SAFETY: the features were detected above.
                unsafe { fma_chains(iters) }
            })
            .into_iter()
            .sum();
            let wall = t.elapsed().as_secs_f64();
            let cpu = process_cpu_secs() - c;
            black_box(sink);
            let flops = threads as f64 * iters as f64 * 12.0 * 8.0 * 2.0;
            return (flops / wall / 1e9, flops / cpu * threads as f64 / 1e9);
        }
    }
    (f64::NAN, f64::NAN)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let m = _mm256_set1_ps(0.999_999);
    let a = _mm256_set1_ps(1e-7);
    let mut acc = [_mm256_set1_ps(1.0); 12];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_ps(*v, m, a);
        }
    }
    let mut out = [0.0f32; 8];
    let mut s = _mm256_setzero_ps();
    for v in acc {
        s = _mm256_add_ps(s, v);
    }
    _mm256_storeu_ps(out.as_mut_ptr(), s);
    out.iter().sum()
}

fn run() {
    let threads = rayon::current_num_threads();
    let (peak_wall, peak) = fma_peak();
    println!(
        "GEMM, {threads} rayon threads. FMA-loop peak of this machine: {peak:.0} GFLOP/s per {threads} \
         CPU-seconds ({peak_wall:.0} by the wall clock); reference Xeon: {REFERENCE_PEAK:.0}."
    );
    println!(
        "\"wall\" is the median wall-clock rate. \"cpu\" divides the work by the median CPU time of all \
         threads (times {threads}): the rate a quiet machine would show; when the two differ a lot, other \
         processes were taking the cores."
    );
    println!(
        "| layout | M,K,N | ours wall | ours cpu | % of 409 (wall) | % of this peak (cpu) | \
         matrixmultiply+split (cpu) | matrixmultiply 1 thread (cpu) | ref. matrixmultiply+rayon | ref. MKL |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for (tb, m, k, n, mm_ref, mkl) in SHAPES {
        let mut rng = SeededRng::new(1);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(k * n);
        let mut c = vec![0.0f32; m * n];
        let gflop = 2.0 * (m * k * n) as f64 / 1e9;
        let (wall, cpu) = median_secs(|| {
            gemm(m, k, n, &a, Transpose::N, black_box(&b), tb, &mut c, false);
            black_box(&c);
        });
        // The same split with matrixmultiply in place of the packed kernel.
        let mm_split = Split {
            packed: false,
            ..Split::DEFAULT
        };
        let (_, mm_cpu) = median_secs(|| {
            gemm_with(
                &mm_split,
                m,
                k,
                n,
                &a,
                Transpose::N,
                black_box(&b),
                tb,
                &mut c,
                false,
            );
            black_box(&c);
        });
        let (rsb, csb) = match tb {
            Transpose::N => (n as isize, 1),
            Transpose::T => (1, k as isize),
        };
        let (_, single_cpu) = median_secs(|| {
            // SAFETY: the strides describe the buffers allocated above.
            unsafe {
                matrixmultiply::sgemm(
                    m,
                    k,
                    n,
                    1.0,
                    a.as_ptr(),
                    k as isize,
                    1,
                    black_box(&b).as_ptr(),
                    rsb,
                    csb,
                    0.0,
                    c.as_mut_ptr(),
                    n as isize,
                    1,
                )
            };
            black_box(&c);
        });
        let g_wall = gflop / wall;
        let g_cpu = gflop / cpu * threads as f64;
        println!(
            "| N{tb:?} | {m},{k},{n} | {g_wall:.0} | {g_cpu:.0} | {:.0}% | {:.0}% | {:.0} | {:.0} | {mm_ref:.0} | {mkl} |",
            100.0 * g_wall / REFERENCE_PEAK,
            100.0 * g_cpu / peak,
            gflop / mm_cpu * threads as f64,
            gflop / single_cpu,
        );
    }
}

/// Linear-layer shapes with few rows (`x·Wᵀ`, W `[N, K]`): the packing-free small-M
/// kernel against matrixmultiply on the same shape, to place `Split::small_m`.
fn small_m_table() {
    let threads = rayon::current_num_threads();
    println!();
    println!("x·Wᵀ with few rows: GFLOP/s by CPU time (times {threads}), small-M kernel vs matrixmultiply+split");
    println!("| M,K,N | small-M | matrixmultiply |");
    println!("|---|---|---|");
    for (m, k, n) in [
        (1, 512, 1536),
        (4, 512, 1536),
        (4, 512, 6144),
        (8, 512, 1536),
        (20, 512, 1536),
        (20, 1024, 512),
        (32, 512, 1536),
        (48, 512, 1536),
        (64, 512, 1536),
        (128, 512, 1536),
    ] {
        let mut rng = SeededRng::new(2);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(k * n);
        let mut c = vec![0.0f32; m * n];
        let gflop = 2.0 * (m * k * n) as f64 / 1e9;
        let mut rate = |split: Split| {
            let (_, cpu) = median_secs(|| {
                gemm_with(
                    &split,
                    m,
                    k,
                    n,
                    &a,
                    Transpose::N,
                    black_box(&b),
                    Transpose::T,
                    &mut c,
                    false,
                );
                black_box(&c);
            });
            gflop / cpu * threads as f64
        };
        let small = rate(Split {
            small_m: usize::MAX,
            ..Split::DEFAULT
        });
        let mm = rate(Split {
            small_m: 0,
            ..Split::DEFAULT
        });
        println!("| {m},{k},{n} | {small:.0} | {mm:.0} |");
    }
}

fn main() {
    // Enter the pool once: every split GEMM below runs on warm workers.
    let (_, pool) = common::pool("HINT_THREADS");
    pool.install(|| {
        if std::env::var("HINT_GEMM_SMALL_ONLY").is_err() {
            run();
        }
        small_m_table();
    });
}
