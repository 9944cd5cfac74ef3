//! A convolution whose weights were transformed at load for a faster algorithm than
//! [`super::gemm::conv2d`] on this CPU: Winograd F(2×2, 3×3) for the 3×3 stride-1 convs
//! (tiles in the lanes where there are ≥ 64 tiles, output channels where there are 12–24),
//! output-channel lanes for the convs with very few positions. Which form a conv runs is
//! [`super::form`]'s (by the built-in rules) or the executor's (by measurement).

use super::Conv2dShape;
use super::form::{ConvForm, F32Conv};
#[cfg(target_arch = "x86_64")]
use super::narrow::NarrowConv;
use super::winograd::WinogradConv;
#[cfg(target_arch = "x86_64")]
use super::winograd_lanes::WinogradLanes;
use crate::cpu::Activation;

/// One convolution's weights, transformed at load for the fastest algorithm this CPU has for its
/// shape.
#[derive(Debug, Clone)]
pub enum PreparedConv {
    /// Winograd F(2×2, 3×3), tiles in the lanes (AVX-512, AVX2+FMA or portable).
    Winograd(WinogradConv),
    /// Winograd F(2×2, 3×3) with output channels in the SIMD lanes, for 12–24 tiles (x86-64,
    /// AVX-512 or AVX2+FMA).
    #[cfg(target_arch = "x86_64")]
    WinogradLanes(WinogradLanes),
    /// Output channels in the SIMD lanes, for convs with very few output positions (x86-64,
    /// AVX-512 or AVX2+FMA).
    #[cfg(target_arch = "x86_64")]
    Narrow(NarrowConv),
}

impl PreparedConv {
    /// The prepared form the built-in rules pick for `s` ([`ConvForm::fixed_f32`]), if it
    /// is one (`None`: the rules pick a GEMM form, or `w` is shorter than the shape needs).
    pub fn new(s: &Conv2dShape, w: &[f32]) -> Option<Self> {
        match F32Conv::new(ConvForm::fixed_f32(s), s, w)? {
            F32Conv::Prepared(p) => Some(p),
            F32Conv::Gemm { .. } => None,
        }
    }

    /// The convolution the weights were prepared for.
    pub fn shape(&self) -> &Conv2dShape {
        match self {
            Self::Winograd(c) => c.shape(),
            #[cfg(target_arch = "x86_64")]
            Self::WinogradLanes(c) => c.shape(),
            #[cfg(target_arch = "x86_64")]
            Self::Narrow(c) => c.shape(),
        }
    }

    /// Scratch floats [`run`](Self::run) needs.
    pub fn scratch_len(&self) -> usize {
        match self {
            Self::Winograd(c) => c.scratch_len(),
            #[cfg(target_arch = "x86_64")]
            Self::WinogradLanes(c) => c.scratch_len(),
            #[cfg(target_arch = "x86_64")]
            Self::Narrow(c) => c.scratch_len(),
        }
    }

    /// Bytes of the transformed weights (held beside the plan's own).
    pub fn weight_bytes(&self) -> usize {
        match self {
            Self::Winograd(c) => c.weight_bytes(),
            #[cfg(target_arch = "x86_64")]
            Self::WinogradLanes(c) => c.weight_bytes(),
            #[cfg(target_arch = "x86_64")]
            Self::Narrow(c) => c.weight_bytes(),
        }
    }

    /// y = act(conv(x, w) + b + residual), as `conv2d` computes it (to f32 rounding).
    pub fn run(
        &self,
        x: &[f32],
        b: Option<&[f32]>,
        residual: Option<&[f32]>,
        act: Activation,
        y: &mut [f32],
        scratch: &mut [f32],
    ) {
        match self {
            Self::Winograd(c) => c.run(x, b, residual, act, y, scratch),
            #[cfg(target_arch = "x86_64")]
            Self::WinogradLanes(c) => c.run(x, b, residual, act, y, scratch),
            #[cfg(target_arch = "x86_64")]
            Self::Narrow(c) => c.run(x, b, residual, act, y, scratch),
        }
    }
}
