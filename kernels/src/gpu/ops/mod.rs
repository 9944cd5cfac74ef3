//! WGSL kernel families: each module holds its shader (`WGSL`), the Rust mirrors of its
//! uniform params and the workgroup counts of a dispatch.
//!
//! Memory convention: binding 0 is the plan's one `array<u32>` storage buffer (weights,
//! then the activation arena; f32 stored as bits, offsets in u32 words), binding 1 the
//! kernel's uniform params.

pub mod attention;
pub mod ddim;
pub mod linear;
pub mod norm;
