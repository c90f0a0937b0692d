//! Neural-network layers built from autograd ops, the optimiser and checkpoints.
//!
//! - [`module`]: the [`module::Module`] trait through which layers report their
//!   parameters by PyTorch name, the forward context [`module::Ctx`] (train/eval,
//!   dropout seeds), and glue between autograd parameters and the optimiser.
//! - [`linear`], [`embedding`]: `Linear`, `Embedding`, positional encodings.
//! - [`norm`]: `LayerNorm` and DiT's adaptive layer norm; [`dropout`]: `Dropout`.
//! - [`attention`]: `MultiheadAttention` with PyTorch's packed projection.
//! - [`transformer`]: `TransformerEncoderLayer` (post-norm and pre-norm, GELU/ReLU).
//! - [`skip_transformer`]: DART's skip-connected ("U-Net") transformer stack.
//! - [`timestep`]: the diffusion timestep embedder.
//! - [`init`]: PyTorch's initialisers.
//! - [`params`]: hierarchical parameter names mirroring PyTorch module paths,
//!   the ordered name → tensor map, parameter counting.
//! - [`optim`]: AdamW with PyTorch's exact semantics, global grad-norm clipping.
//! - [`schedule`]: learning-rate schedules (constant, linear to zero, warm-up + cosine).
//! - [`ema`]: the exponential moving average of the weights.
//! - [`checkpoint`]: safetensors checkpoints with PyTorch names, config metadata
//!   and the full training state, saved atomically and loaded with checks.

pub mod attention;
pub mod checkpoint;
pub mod dropout;
pub mod ema;
pub mod embedding;
pub mod init;
pub mod linear;
pub mod module;
pub mod norm;
pub mod optim;
pub mod params;
pub mod schedule;
pub mod skip_transformer;
pub mod timestep;
pub mod transformer;
