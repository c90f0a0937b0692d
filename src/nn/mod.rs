//! Neural-network layers built from autograd ops, the optimiser and checkpoints.
//!
//! - [`module`]: the [`module::Module`] trait through which layers report their
//!   parameters by PyTorch name, the forward context [`module::Ctx`] (train/eval,
//!   dropout seeds), and glue between autograd parameters and the optimiser.
//! - [`linear`], [`embedding`]: `Linear`, `Embedding`, positional encodings.
//! - [`init`]: PyTorch's initialisers.
//! - [`params`]: hierarchical parameter names mirroring PyTorch module paths,
//!   the ordered name → tensor map, parameter counting.
//! - [`optim`]: AdamW with PyTorch's exact semantics, global grad-norm clipping.
//! - [`schedule`]: learning-rate schedules (constant, linear to zero, warm-up + cosine).
//! - [`ema`]: the exponential moving average of the weights.
//! - [`checkpoint`]: safetensors checkpoints with PyTorch names, config metadata
//!   and the full training state, saved atomically and loaded with checks.

pub mod checkpoint;
pub mod ema;
pub mod embedding;
pub mod init;
pub mod linear;
pub mod module;
pub mod optim;
pub mod params;
pub mod schedule;
