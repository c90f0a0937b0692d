//! End-to-end gradient check of a small post-norm transformer encoder block (attention with
//! key padding and dropout, layer norms, GELU feed-forward, residuals) built from the
//! autograd ops: every parameter and every input element against finite differences.

#[path = "autograd_support/encoder_block.rs"]
mod encoder_block;

use encoder_block::EncoderBlock;
use hint::autograd::gradcheck::{check_gradients, Tolerance};
use hint::autograd::Var;
use hint::tensor::Tensor;

#[test]
fn encoder_block_gradients_match_finite_differences() {
    let (b, t, d, heads, ff) = (2, 3, 8, 2, 16);
    let block = EncoderBlock::new(d, heads, ff, 40);
    let x = Tensor::randn(&[b, t, d], 41);
    // Batch 1 pads its last key.
    let pad = [false, false, false, false, false, true];
    let mut inputs: Vec<Tensor> = vec![x];
    inputs.extend(block.params().iter().map(|p| (*p.value()).clone()));
    let refs: Vec<&Tensor> = inputs.iter().collect();
    let f = |v: &[Var]| {
        let blk = block.with_params(&v[1..]);
        // A loss that mixes every output element non-uniformly, like y.square().mean().
        blk.forward(&v[0], 0.1, 7, Some(&pad)).square().mean()
    };
    let report = check_gradients(f, &refs, Tolerance::default())
        .unwrap_or_else(|e| panic!("encoder block gradcheck: {e}"));
    assert_eq!(
        report.checked,
        inputs.iter().map(|t| t.numel()).sum::<usize>()
    );
    println!("encoder block gradcheck: {report:?}");
}
