//! Same seed, same bits, whatever the rayon thread count: a forward and backward pass of an
//! encoder block (GEMMs large enough to be split across threads, fused attention with key
//! padding and dropout, layer norms and GELU over enough rows to run in parallel) inside a
//! 1-thread and a 2-thread pool must give identical outputs and gradients, bit for bit.

#[path = "autograd_support/encoder_block.rs"]
mod encoder_block;

use encoder_block::EncoderBlock;
use hint::autograd::Var;
use hint::tensor::Tensor;

fn bits(t: &Tensor) -> Vec<u32> {
    t.data().iter().map(|v| v.to_bits()).collect()
}

/// Output and every gradient (input first, then parameters), as raw bits.
fn step(threads: usize) -> Vec<Vec<u32>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    pool.install(|| {
        // B·T = 256 rows of width 128: the Linear GEMMs (256x128x256 and their
        // backward) split by rows, and the 32768-value row kernels run in parallel.
        let (b, t, d, heads, ff) = (8, 32, 128, 4, 256);
        let block = EncoderBlock::new(d, heads, ff, 3);
        let x = Var::param(Tensor::randn(&[b, t, d], 4));
        let mut pad = vec![false; b * t];
        pad[t - 5..t].fill(true);
        let y = block.forward(&x, 0.1, 11, Some(&pad));
        let loss = y.square().mean();
        let grads = loss.backward();
        let mut out = vec![bits(&y.value()), bits(&loss.value())];
        out.push(bits(grads.get(&x).expect("input gradient")));
        for p in block.params() {
            out.push(bits(grads.get(p).expect("parameter gradient")));
        }
        out
    })
}

#[test]
fn one_and_two_threads_give_identical_bits() {
    let one = step(1);
    let two = step(2);
    assert_eq!(one.len(), two.len());
    for (i, (a, b)) in one.iter().zip(&two).enumerate() {
        let first = a.iter().zip(b).position(|(x, y)| x != y);
        assert!(first.is_none(), "tensor {i} differs at element {first:?}");
    }
    // The run is not trivially constant: dropout and the gradients are live.
    assert!(one[2].iter().any(|&v| f32::from_bits(v) != 0.0));
    let again = step(2);
    assert_eq!(two, again, "two runs on two threads agree");
}
