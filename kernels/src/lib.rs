#![doc = include_str!("../README.md")]
#![warn(missing_docs)]
// Kernels take shapes, inputs, outputs and scratch as separate arguments on purpose: no
// per-call structs to build on the hot path.
#![allow(clippy::too_many_arguments)]

pub mod arena;
pub mod cpu;
#[cfg(feature = "gpu")]
pub mod gpu;
