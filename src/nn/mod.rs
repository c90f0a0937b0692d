//! Neural-network layers built from autograd ops, the optimiser and checkpoints.
