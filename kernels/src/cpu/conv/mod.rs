//! 2-D convolution, NCHW (batch 1), weights `[out_c, in_c, kh, kw]`, with the bias, a
//! residual add and the activation fused (the folded-BatchNorm ResNet block's epilogue).
//!
//! One file per form; every form computes what [`reference::reference_conv2d`] computes
//! (f32 forms to rounding, int8 forms bit-identically to [`int8::conv2d_int8`]):
//!
//! - [`gemm`]: [`gemm::conv2d`], the default f32 form for every shape (im2col packed
//!   straight into GEMM panels);
//! - `direct` (AVX-512): the no-im2col path [`gemm::conv2d`] takes for conv1 and the
//!   layer1/layer2 convs;
//! - [`winograd`]: Winograd F(2×2, 3×3), tiles in the lanes (3×3 stride-1, many positions);
//! - `winograd_lanes` (AVX-512): Winograd with output channels in the lanes (12–24 tiles);
//! - `narrow` (AVX-512): output channels in the lanes for ≤ 24 positions;
//! - [`prepared`]: [`prepared::PreparedConv`], the forms whose weights are transformed
//!   once, at load (winograd, winograd_lanes, narrow);
//! - [`form`]: every form by name ([`form::ConvForm`]), which of them run a shape on this
//!   CPU, and the built-in choice the executor's measurement replaces;
//! - [`int8`]: the int8 reference (im2col) and the quantisation types;
//! - [`int8_packed`]: the int8 fast path on weights packed at load;
//! - [`reference`](mod@reference): the naive loop nest, the oracle of the tests.
//!
//! This module holds what the forms share: the [`Conv2dShape`] and the threading switch.

#[cfg(target_arch = "x86_64")]
mod direct;
pub mod form;
pub mod gemm;
pub mod int8;
pub mod int8_packed;
#[cfg(target_arch = "x86_64")]
pub mod narrow;
pub mod prepared;
pub mod reference;
#[cfg(test)]
mod testing;
pub mod winograd;
#[cfg(target_arch = "x86_64")]
pub mod winograd_lanes;

use crate::cpu::sgemm::NR_MAX;

/// Shape of one convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Conv2dShape {
    /// Input channels.
    pub in_c: usize,
    /// Input rows.
    pub in_h: usize,
    /// Input columns.
    pub in_w: usize,
    /// Output channels.
    pub out_c: usize,
    /// Kernel rows.
    pub kh: usize,
    /// Kernel columns.
    pub kw: usize,
    /// Step between windows, on both axes.
    pub stride: usize,
    /// Zero cells added on every side, on both axes.
    pub pad: usize,
}

impl Conv2dShape {
    /// Output rows (0 for a window that does not fit or stride 0).
    pub const fn out_h(&self) -> usize {
        if self.stride == 0 || self.in_h + 2 * self.pad < self.kh {
            return 0;
        }
        (self.in_h + 2 * self.pad - self.kh) / self.stride + 1
    }
    /// Output columns (0 for a window that does not fit or stride 0).
    pub const fn out_w(&self) -> usize {
        if self.stride == 0 || self.in_w + 2 * self.pad < self.kw {
            return 0;
        }
        (self.in_w + 2 * self.pad - self.kw) / self.stride + 1
    }
    /// Elements of the NCHW input `[in_c, in_h, in_w]` (batch 1).
    pub const fn input_len(&self) -> usize {
        self.in_c * self.in_h * self.in_w
    }
    /// Elements of the output `[out_c, out_h, out_w]`.
    pub const fn output_len(&self) -> usize {
        self.out_c * self.out_h() * self.out_w()
    }
    /// Elements of the weights `[out_c, in_c, kh, kw]`.
    pub const fn weight_len(&self) -> usize {
        self.out_c * self.in_c * self.kh * self.kw
    }
    /// Multiply-adds of one call.
    pub const fn macs(&self) -> usize {
        self.output_len() * self.in_c * self.kh * self.kw
    }
    /// GEMM depth: `in_c · kh · kw`.
    pub const fn depth(&self) -> usize {
        self.in_c * self.kh * self.kw
    }
    /// Few output positions (the deep layers): [`gemm::conv2d`] splits output channels, not
    /// positions, between its two threads.
    pub const fn is_narrow(&self) -> bool {
        (self.out_h() * self.out_w()).div_ceil(NR_MAX) < 8
    }
    /// Scratch elements [`gemm::conv2d`] needs: wide convs, one packed im2col panel per thread;
    /// narrow ones, the whole im2col matrix per thread (columns rounded up to [`NR_MAX`]).
    /// Stride-1 convs that the AVX-512 path runs without im2col also need room for two
    /// padded copies of the input.
    pub const fn scratch_len(&self) -> usize {
        let cols = (self.out_h() * self.out_w()).div_ceil(NR_MAX) * NR_MAX;
        let packed = if self.is_narrow() {
            2 * self.depth() * cols
        } else {
            2 * self.depth() * NR_MAX
        };
        #[cfg(target_arch = "x86_64")]
        if !self.is_narrow() && direct::applies(self) {
            let direct = 2 * direct::scratch_half(self);
            return if direct > packed { direct } else { packed };
        }
        packed
    }
}

/// Below this many multiply-adds a fork/join costs more than it saves (the im2col and
/// int8 forms run on one thread below it).
pub(crate) const PARALLEL_MACS: usize = 1 << 18;

/// `MIDMOE_THREADS=1` runs the convolutions on the calling thread only (for 1-thread
/// comparisons; the default is the two-way [`crate::cpu::parallel::join`]).
pub fn single_threaded() -> bool {
    use std::sync::OnceLock;
    static ONE: OnceLock<bool> = OnceLock::new();
    *ONE.get_or_init(|| std::env::var("MIDMOE_THREADS").is_ok_and(|v| v.trim() == "1"))
}
