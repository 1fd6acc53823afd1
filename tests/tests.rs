//! Integration tests of the core library: one test binary, one module per concern.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

mod alloc;
mod autotraits;
mod bad_input;
mod budget;
mod common;
mod conformance;
mod drift;
mod exact_gp;
mod fit;
mod forgetting;
mod gradients;
mod learner;
mod persist;
mod prior;
mod pruning;
mod split;
mod tree;
