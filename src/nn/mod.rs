//! Neural-network layers built from autograd ops, the optimiser and checkpoints.
//!
//! - [`params`]: hierarchical parameter names mirroring PyTorch module paths,
//!   the ordered name → tensor map, parameter counting.
//! - [`optim`]: AdamW with PyTorch's exact semantics, global grad-norm clipping.
//! - [`schedule`]: learning-rate schedules (constant, linear to zero, warm-up + cosine).
//! - [`ema`]: the exponential moving average of the weights.
//! - [`checkpoint`]: safetensors checkpoints with PyTorch names, config metadata
//!   and the full training state, saved atomically and loaded with checks.

pub mod checkpoint;
pub mod ema;
pub mod optim;
pub mod params;
pub mod schedule;
