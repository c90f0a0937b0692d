//! # hint
//!
//! A pure-Rust implementation of HINT, "Hierarchical Interaction Modeling for
//! Autoregressive Multi-Human Motion Generation". The crate is layered so that
//! lower layers never import higher ones:
//!
//! - [`tensor`]: plain `f32` tensors, the rayon-parallel GEMM, row kernels, seeded RNGs.
//! - [`autograd`]: the tape that records operations and runs their backward passes.
//! - [`nn`]: layers built from autograd ops, the optimiser, checkpoints.
//! - [`hint`]: the paper itself: skeleton and motion data, canonical space,
//!   text conditions, the motion VAE, the interaction-aware denoiser, training and generation.
//!
//! `docs/ARCHITECTURE.md` maps each equation of the paper to the file that holds it.

#![warn(missing_docs)]

pub mod autograd;
pub mod hint;
pub mod nn;
pub mod tensor;
