//! CPU kernels. Each works on caller-provided slices and allocates nothing per call.
//! Shapes are checked once when a plan is built, not per call: kernels assume the slices
//! have the lengths their shape structs say (and panic-free `get`s guard the rest).

pub mod attention;
pub mod conv;
pub mod elementwise;
pub mod image;
pub mod isa;
pub mod layout;
pub mod linear;
pub mod norm;
pub mod parallel;
pub mod pool;
pub mod sgemm;
pub mod vmath;

/// An activation fused into the op that produces its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Activation {
    /// Identity.
    #[default]
    None,
    /// `max(x, 0)`.
    Relu,
    /// Exact GELU (erf), PyTorch's default.
    Gelu,
}

impl Activation {
    /// The activation of one value.
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Self::None => x,
            Self::Relu => x.max(0.0),
            Self::Gelu => elementwise::gelu(x),
        }
    }
}
