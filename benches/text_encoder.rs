//! Text encoder speed: one 20-token caption, and a batch of 64 such captions, on 2 threads.
//!
//! Run: `cargo bench --bench text_encoder` (weights from `HINT_TEXT_ENCODER` or the cache,
//! fetched on first use). Prints the median and the fastest of timed repeats after warm-up.

mod common;

use hint::hint::text::TextEncoder;
use hint::tensor::gemm::{gemm, Transpose};

/// The encoder's matrix products alone for `rows` packed tokens: per layer `[rows, D]·[D, 3D]`,
/// `[rows, D]·[D, D]`, `[rows, D]·[D, F]`, `[rows, F]·[F, D]`. The floor the forward pass is
/// compared with, side by side in the same run (absolute times on a shared machine drift).
fn matmul_floor(rows: usize, layers: usize, d: usize, f: usize) -> impl FnMut() {
    let shapes = [(d, 3 * d), (d, d), (d, f), (f, d)];
    let bufs: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = shapes
        .iter()
        .map(|&(k, n)| (vec![0.01; rows * k], vec![0.02; k * n], vec![0.0; rows * n]))
        .collect();
    let mut bufs = bufs;
    move || {
        for _ in 0..layers {
            for (&(k, n), (a, b, c)) in shapes.iter().zip(bufs.iter_mut()) {
                gemm(rows, k, n, a, Transpose::N, b, Transpose::N, c, true);
            }
        }
    }
}

/// Timings of `reps` calls of `f` after `warm` untimed ones: (median wall ms, fastest wall ms,
/// mean CPU ms over all threads, or NaN where unavailable).
fn time_ms(warm: usize, reps: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    for _ in 0..warm {
        f();
    }
    let cpu0 = common::cpu_ns();
    let t = common::samples_ms(0, reps, f);
    let cpu = match (cpu0, common::cpu_ns()) {
        (Some(a), Some(b)) => (b - a) as f64 / 1e6 / reps as f64,
        _ => f64::NAN,
    };
    let fastest = common::min(&t);
    (common::median(t), fastest, cpu)
}

fn main() {
    let (threads, pool) = common::pool("HINT_BENCH_THREADS");
    // Enter the pool once: every GEMM split and attention task then runs on warm workers.
    pool.install(|| {
        let enc = match TextEncoder::open(None) {
            Ok(e) => e,
            Err(e) => {
                eprintln!("text_encoder bench: {e}");
                std::process::exit(1);
            }
        };
        // 18 word pieces + [CLS] + [SEP] = 20 tokens.
        let caption = "a man walks up to a woman, takes her hands and they slowly dance in a circle";
        let ids = enc.tokenizer().encode(caption).ids;
        assert_eq!(ids.len(), 20, "the bench caption should be 20 tokens, is {}", ids.len());
        let model = enc.model();

        let (tok_med, _, _) = time_ms(20, 200, || {
            std::hint::black_box(enc.tokenizer().encode(caption));
        });
        let one: Vec<&[u32]> = vec![&ids];
        let (one_med, one_min, one_cpu) = time_ms(5, 50, || {
            std::hint::black_box(model.forward(&one));
        });
        let batch: Vec<&[u32]> = vec![&ids; 64];
        let (b_med, b_min, b_cpu) = time_ms(2, 15, || {
            std::hint::black_box(model.forward(&batch));
        });
        let texts = vec![caption; 64];
        let (e_med, _, _) = time_ms(2, 15, || {
            std::hint::black_box(enc.encode_batch(&texts));
        });
        let c = model.config();
        let (f1_med, _, f1_cpu) = time_ms(5, 50, matmul_floor(20, c.layers, c.hidden, c.intermediate));
        let (f64_med, _, f64_cpu) = time_ms(2, 15, matmul_floor(20 * 64, c.layers, c.hidden, c.intermediate));
        let flop_per_token: f64 = {
            let c = model.config();
            let (d, f) = (c.hidden as f64, c.intermediate as f64);
            c.layers as f64 * 2.0 * (4.0 * d * d + 2.0 * d * f)
        };
        println!("text_encoder bench, {threads} threads, caption of {} tokens", ids.len());
        println!("(wall: median and fastest; cpu: mean CPU time of all threads per call)");
        println!("  tokenize one caption           {tok_med:9.4} ms");
        println!(
            "  forward, one caption           {one_med:9.3} ms median, {one_min:.3} ms min, cpu {one_cpu:.3} ms  ({:.1} GFLOP/s at the median)",
            flop_per_token * 20.0 / one_med / 1e6
        );
        println!(
            "  forward, batch of 64           {b_med:9.3} ms median, {b_min:.3} ms min, cpu {b_cpu:.3} ms  = {:.3} ms per caption ({:.1} GFLOP/s)",
            b_med / 64.0,
            flop_per_token * 20.0 * 64.0 / b_med / 1e6
        );
        println!(
            "  matmuls alone (the floor)      one caption {f1_med:.3} ms (cpu {f1_cpu:.3}), {:.0}% of the forward's wall; batch of 64 {f64_med:.3} ms (cpu {f64_cpu:.3}), {:.0}%",
            100.0 * f1_med / one_med,
            100.0 * f64_med / b_med
        );
        println!(
            "  encode_batch, 64 texts (tokenize + forward + copy out) {e_med:.3} ms = {:.3} ms per caption",
            e_med / 64.0
        );
    });
}
