//! WGSL kernel families: each a `.wgsl` file in `kernels/src/wgsl/`, its params structs and
//! dispatch functions.

pub mod conv;
pub mod image;
