//! The WGSL backend: compute kernels on wgpu over one storage buffer per plan.

pub mod ops;
