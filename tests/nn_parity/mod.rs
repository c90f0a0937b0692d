//! Support code of `tests/nn_torch_parity.rs` (a directory, so cargo does not
//! build it as a test of its own).

pub mod cases;
pub mod harness;
