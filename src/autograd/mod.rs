//! The tape: records operations in execution order and runs their backward passes in reverse.
//!
//! - [`tape`]: [`Var`] (a cheap handle to a value in the graph), [`Gradients`], [`no_grad`].
//! - [`ops`]: the differentiable operations, one file per family, each holding its forward,
//!   its backward and its gradient checks together: elementwise arithmetic with broadcasting,
//!   matmul (and the fused `linear`), reductions, shape moves, softmax, layer norm,
//!   activations, dropout, losses and fused scaled-dot-product attention.
//! - [`gradcheck`]: central finite differences, the independent check every op is tested with.
//!
//! A training step reads:
//! ```
//! use hint::autograd::Var;
//! use hint::tensor::{Tensor, Transpose};
//! let w = Var::param(Tensor::randn(&[3, 4], 1));
//! let x = Var::constant(Tensor::randn(&[2, 4], 2));
//! let loss = x.matmul_t(&w, Transpose::N, Transpose::T).square().mean();
//! let grads = loss.backward();
//! let gw = grads.get(&w).unwrap();
//! w.update(|t| {
//!     for (p, g) in t.data_mut().iter_mut().zip(gw.data()) {
//!         *p -= 0.1 * g;
//!     }
//! });
//! ```

pub mod gradcheck;
pub mod ops;
pub mod packed_weights;
pub mod tape;

pub use ops::attention::{
    attention_packed, attention_q_kv, attention_qkv, scaled_dot_product_attention, AttentionMasks,
};
pub use ops::shape::concat;
pub use tape::{clear_tape, is_recording, needs_grad, no_grad, tape_len, Gradients, Var};
