//! The WGSL backend: compute kernels over one storage buffer per plan (see [`ops`]).

pub mod ops;
