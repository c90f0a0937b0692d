//! Forward + backward of one post-norm transformer encoder block built from the autograd
//! ops (GELU, dropout 0.1, B = 64, T = 24, loss = mean(y²)), beside PyTorch's figures from
//! PERF-BASELINES.md (`nn.TransformerEncoderLayer`, 2 threads, same machine kind), then a
//! breakdown of where the time goes: each op of the block timed alone (forward + backward,
//! at the block's shapes) times the number of times the block uses it.
//!
//! Run: `cargo bench --bench encoder_block` (threads: `HINT_THREADS`, default 2).

mod common;
#[path = "../tests/autograd_support/encoder_block.rs"]
mod encoder_block;

use common::{cpu_ms, median, min, samples_ms};
use encoder_block::EncoderBlock;
use hint::autograd::{attention_qkv, no_grad, AttentionMasks, Var};
use hint::tensor::Tensor;

const B: usize = 64;
const T: usize = 24;
const P: f32 = 0.1;

/// Median wall time in ms of `f` over `reps` runs after `warm` warm-up runs.
fn time_ms(warm: usize, reps: usize, f: impl FnMut()) -> f64 {
    median(samples_ms(warm, reps, f))
}

/// Median wall ms and mean CPU ms (all threads) of `op`'s forward + backward on fresh
/// parameter inputs, with the cost of cloning the seed gradient subtracted.
fn op_ms(reps: usize, inputs: &[Tensor], op: impl Fn(&[Var]) -> Var) -> (f64, f64) {
    let vars: Vec<Var> = inputs.iter().map(|t| Var::param(t.clone())).collect();
    let out_shape = op(&vars).shape().to_vec();
    hint::autograd::clear_tape();
    let seed = Tensor::ones(&out_shape);
    let clone = time_ms(2, reps, || {
        std::hint::black_box(seed.clone());
    });
    let c0 = cpu_ms().unwrap_or(0.0);
    let _ = time_ms(0, reps, || {
        std::hint::black_box(seed.clone());
    });
    let c1 = cpu_ms().unwrap_or(0.0);
    let total = time_ms(2, reps, || {
        let y = op(&vars);
        std::hint::black_box(y.backward_with(seed.clone()));
    });
    let c2 = cpu_ms().unwrap_or(0.0);
    let cpu = ((c2 - c1) / (reps + 2) as f64 - (c1 - c0) / reps as f64).max(0.0);
    ((total - clone).max(0.0), cpu)
}

fn run(d: usize, heads: usize, ff: usize, torch: &str, torch_fwd: &str, steps: usize) {
    let block = EncoderBlock::new(d, heads, ff, 1);
    let x = Var::constant(Tensor::randn(&[B, T, d], 2));
    let mut seed = 0u64;
    let mut one_step = || {
        seed += 10;
        let loss = block.forward(&x, P, seed, None).square().mean();
        std::hint::black_box(loss.backward());
    };
    for _ in 0..3 {
        one_step();
    }
    let cpu0 = cpu_ms();
    let step = samples_ms(0, steps, one_step);
    let cpu_step = cpu_ms().zip(cpu0).map(|(b, a)| (b - a) / steps as f64);
    let fwd = samples_ms(3, steps, || {
        std::hint::black_box(no_grad(|| block.forward(&x, 0.0, 0, None)));
    });
    let (step_ms, fwd_ms) = (median(step.clone()), median(fwd.clone()));
    println!(
        "encoder block d={d} heads={heads} ff={ff} B={B} T={T}: forward+backward median {step_ms:.2} ms/step \
         (min {:.2}; PyTorch {torch} ms); forward only, eval, median {fwd_ms:.2} ms (min {:.2}; \
         PyTorch eval fast path {torch_fwd} ms)",
        min(&step),
        min(&fwd)
    );
    if let Some(c) = cpu_step {
        println!(
            "  CPU time per forward+backward step, all threads: {c:.1} ms (with {} threads busy, \
             an idle machine's wall time would be about {:.1} ms)",
            rayon::current_num_threads(),
            c / rayon::current_num_threads() as f64
        );
    }

    // Where the time goes: each op alone at the block's shapes, times its count.
    let reps = steps.max(5);
    let (bt, r) = (B * T, reps);
    let xd = Tensor::randn(&[B, T, d], 3);
    let xf = Tensor::randn(&[B, T, ff], 4);
    let wdd = Tensor::randn(&[d, d], 5);
    let w3d = Tensor::randn(&[3 * d, d], 10);
    let v3d = Tensor::randn(&[3 * d], 11);
    let x3d = Tensor::randn(&[B, T, 3 * d], 12);
    let wfd = Tensor::randn(&[ff, d], 6);
    let wdf = Tensor::randn(&[d, ff], 7);
    let vd = Tensor::randn(&[d], 8);
    let vf = Tensor::randn(&[ff], 9);
    let lin_b = |v: &[Var]| v[0].linear(&v[1], Some(&v[2]));
    let rows: Vec<(&str, f64, (f64, f64))> = vec![
        (
            "linear x·Wᵀ+b, D→3D (fused q|k|v)",
            1.0,
            op_ms(r, &[xd.clone(), w3d, v3d], lin_b),
        ),
        (
            "linear x·Wᵀ+b, D→D (out)",
            1.0,
            op_ms(r, &[xd.clone(), wdd, vd.clone()], lin_b),
        ),
        (
            "linear x·Wᵀ+b, D→FF",
            1.0,
            op_ms(r, &[xd.clone(), wfd, vf.clone()], lin_b),
        ),
        (
            "linear x·Wᵀ+b, FF→D",
            1.0,
            op_ms(r, &[xf.clone(), wdf, vd.clone()], lin_b),
        ),
        (
            "attention (fused, dropout on weights)",
            1.0,
            op_ms(r, &[x3d], |v| {
                attention_qkv(&v[0], heads, AttentionMasks::default(), P, 1)
            }),
        ),
        (
            "residual add",
            2.0,
            op_ms(r, &[xd.clone(), xd.clone()], |v| v[0].add(&v[1])),
        ),
        (
            "layer_norm (affine)",
            2.0,
            op_ms(r, &[xd.clone(), vd.clone(), vd], |v| {
                v[0].layer_norm(Some(&v[1]), Some(&v[2]), 1e-5)
            }),
        ),
        (
            "gelu [B,T,FF]",
            1.0,
            op_ms(r, std::slice::from_ref(&xf), |v| v[0].gelu()),
        ),
        (
            "dropout [B,T,D]",
            2.0,
            op_ms(r, std::slice::from_ref(&xd), |v| v[0].dropout(P, 5)),
        ),
        (
            "dropout [B,T,FF]",
            1.0,
            op_ms(r, std::slice::from_ref(&xf), |v| v[0].dropout(P, 6)),
        ),
        (
            "loss square+mean",
            1.0,
            op_ms(r, std::slice::from_ref(&xd), |v| v[0].square().mean()),
        ),
    ];
    let total: f64 = rows.iter().map(|(_, n, (ms, _))| n * ms).sum();
    let matmul: f64 = rows.iter().take(4).map(|(_, n, (ms, _))| n * ms).sum();
    let cpu_total: f64 = rows.iter().map(|(_, n, (_, c))| n * c).sum();
    let cpu_matmul: f64 = rows.iter().take(4).map(|(_, n, (_, c))| n * c).sum();
    println!(
        "  breakdown (op alone, forward+backward, x count per block; wall median | CPU all threads):"
    );
    for (name, n, (ms, c)) in &rows {
        println!(
            "    {name:<40} {n:>2} x {ms:7.3} ms = {:7.2} ms | CPU {:7.2} ms",
            n * ms,
            n * c
        );
    }
    println!(
        "  CPU time: Linear layers {cpu_matmul:.1} ms ({:.0}% of the parts), everything else {:.1} ms",
        100.0 * cpu_matmul / cpu_total.max(1e-9),
        cpu_total - cpu_matmul
    );
    // Three GEMMs per Linear (forward, input gradient, weight gradient).
    let gflop = 2.0 * 3.0 * (bt * (4 * d * d + 2 * d * ff)) as f64 / 1e9;
    println!(
        "  Linear layers (GEMMs, bias fused) {matmul:.2} ms ({gflop:.1} GFLOP, {:.0} GFLOP/s); everything else {:.2} ms; \
         parts sum to {total:.2} ms, the rest of the measured step ({:.2} ms) is tape, allocation and cache effects",
        gflop / (matmul / 1e3),
        total - matmul,
        step_ms - total
    );
}

fn main() {
    let (threads, pool) = common::pool("HINT_THREADS");
    println!("encoder_block bench, {threads} rayon threads (PyTorch figures: 2 threads, PERF-BASELINES.md)");
    pool.install(|| {
        run(512, 4, 1024, "114–126", "23–25", 15);
        run(128, 4, 256, "16.2–16.4", "2.4–2.75", 40);
    });
}
