//! Op kernels for midmoe's models, and the arena planner they run on.
//!
//! - [`cpu`]: the CPU backend — and the reference every WGSL kernel is tested against. Every
//!   kernel works on caller-provided slices (inputs `&[f32]`, output `&mut [f32]`, scratch
//!   where needed) and allocates nothing per call.
//! - `gpu` (feature `gpu`, default): the WGSL backend on wgpu — the device context, typed
//!   errors, the kernel families and the `--backend` choice.
//! - [`arena`]: gives every tensor of a plan an offset in one buffer from the tensors'
//!   lifetimes, so memory of dead tensors is reused.
//!
//! Layout: NCHW for images and feature maps, `[rows, features]` row-major for token
//! sequences, PyTorch weight layouts (`[out, in]`, `[out_c, in_c, kh, kw]`).

// Kernels take shapes, inputs, outputs and scratch as separate arguments on purpose: no
// per-call structs to build on the hot path.
#![allow(clippy::too_many_arguments)]

pub mod arena;
pub mod cpu;
#[cfg(feature = "gpu")]
pub mod gpu;
