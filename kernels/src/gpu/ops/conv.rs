//! Convolution kernels: plan ops `Conv2d` (f32, `conv2d.wgsl`) and `Conv2dInt8`
//! ([`int8`], `conv2d_int8.wgsl`).
//!
//! [`WGSL`] computes exactly what [`crate::cpu::conv::gemm::conv2d`] does: batch 1, NCHW input
//! `[in_c, in_h, in_w]`, weights `[out_c, in_c, kh, kw]`, output and residual
//! `[out_c, out_h, out_w]`, `y = act(conv(x, w) + bias + residual)` (bias, then residual,
//! then the activation, as the CPU epilogue). Every invocation computes 4 output channels ×
//! 4 output pixels in registers without barriers (the variant that runs tolerably on
//! lavapipe); the summation order differs from the CPU GEMM, so results agree to f32
//! rounding, not bit for bit.
//!
//! Memory convention (all kernel families): one `array<u32>` storage buffer at binding 0,
//! f32 values stored as their bits, every operand a word offset; the params uniform at
//! binding 1; entry point `main`.

pub mod int8;

use crate::cpu::Activation;
use crate::cpu::conv::Conv2dShape;

/// The f32 convolution shader (entry point `main`).
pub const WGSL: &str = include_str!("../../wgsl/conv2d.wgsl");

/// Invocations per workgroup of the conv and image shaders (`WORKGROUP` in the .wgsl files).
pub const WORKGROUP: u32 = 64;
/// Output channels of one conv invocation (a 4 × [`PX_TILE`] register tile).
pub const OC_TILE: usize = 4;
/// Output pixels of one conv invocation (see [`OC_TILE`]).
pub const PX_TILE: usize = 4;

pub(crate) const HAS_BIAS: u32 = 1;
pub(crate) const HAS_RESIDUAL: u32 = 2;

/// Why a kernel's params cannot be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ParamsError {
    /// A tensor ends past what a u32 word index reaches.
    #[error("{what} ends at word {end}, past the 32-bit word index range")]
    TooLarge {
        /// Which tensor.
        what: &'static str,
        /// The word just past its end.
        end: u64,
    },
    /// The int8 weights were quantised for another shape.
    #[error(
        "int8 weights are {out_c}×{k} (k padded to {k_padded}), the conv needs {want_out_c}×{want_k}"
    )]
    WeightsMismatch {
        /// Output channels the weights were quantised for.
        out_c: usize,
        /// Reduction depth the weights were quantised for.
        k: usize,
        /// That depth after padding.
        k_padded: usize,
        /// Output channels the conv needs.
        want_out_c: usize,
        /// Reduction depth the conv needs.
        want_k: usize,
    },
}

/// Word offsets of a convolution's operands in the plan's buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvOperands {
    /// Word offset of the input `[in_c, in_h, in_w]`.
    pub x: usize,
    /// f32 weights ([`Conv2dParams`]) or the packed int8 block ([`int8::pack_int8_weights`]).
    pub w: usize,
    /// Word offset of the bias `[out_c]`, if any.
    pub bias: Option<usize>,
    /// Word offset of the residual `[out_c, out_h, out_w]` added before the activation, if any.
    pub residual: Option<usize>,
    /// Word offset of the output `[out_c, out_h, out_w]`.
    pub y: usize,
}

/// The shader's code for an activation (`ACT_*` in the .wgsl files).
pub(crate) const fn act_code(act: Activation) -> u32 {
    match act {
        Activation::None => 0,
        Activation::Relu => 1,
        Activation::Gelu => 2,
    }
}

/// `offset + len` as a u32, or [`ParamsError::TooLarge`].
pub(crate) fn word(what: &'static str, offset: usize, len: usize) -> Result<u32, ParamsError> {
    let end = offset as u64 + len as u64;
    if end > u64::from(u32::MAX) {
        return Err(ParamsError::TooLarge { what, end });
    }
    Ok(offset as u32)
}

/// A shape value as u32 (shapes that large overflow some tensor's end first).
pub(crate) fn dim(what: &'static str, v: usize) -> Result<u32, ParamsError> {
    u32::try_from(v).map_err(|_| ParamsError::TooLarge {
        what,
        end: v as u64,
    })
}

/// Workgroup counts covering `invocations` (see [`super::groups_1d`]; none for none).
pub(crate) fn grid(invocations: u64) -> [u32; 3] {
    if invocations == 0 {
        return [0, 0, 0];
    }
    // Tensors fit in u32 words (checked by the params), so their tile counts do too.
    super::groups_1d(u32::try_from(invocations).unwrap_or(u32::MAX), WORKGROUP)
}

/// Register-tile invocations of a conv: one per 4 channels × 4 pixels.
pub(crate) fn tiles(s: &Conv2dShape) -> u64 {
    let n = (s.out_h() * s.out_w()) as u64;
    n.div_ceil(PX_TILE as u64) * (s.out_c as u64).div_ceil(OC_TILE as u64)
}

/// The uniform of [`WGSL`] (`Params` there, field for field).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Conv2dParams {
    /// Word offset of the input `[in_c, in_h, in_w]`.
    pub x_off: u32,
    /// Word offset of the weights `[out_c, in_c, kh, kw]`.
    pub w_off: u32,
    /// Word offset of the bias `[out_c]` (unused without `flags` bit 0).
    pub b_off: u32,
    /// Word offset of the residual (unused without `flags` bit 1).
    pub res_off: u32,
    /// Word offset of the output `[out_c, out_h, out_w]`.
    pub y_off: u32,
    /// Input channels.
    pub in_c: u32,
    /// Input rows.
    pub in_h: u32,
    /// Input columns.
    pub in_w: u32,
    /// Output channels.
    pub out_c: u32,
    /// Output rows.
    pub out_h: u32,
    /// Output columns.
    pub out_w: u32,
    /// Kernel rows.
    pub kh: u32,
    /// Kernel columns.
    pub kw: u32,
    /// Step between windows, both axes.
    pub stride: u32,
    /// Zero padding on every side, both axes.
    pub pad: u32,
    /// Bit 0: bias present; bit 1: residual present.
    pub flags: u32,
    /// 0 none, 1 ReLU, 2 GELU.
    pub act: u32,
    /// Pads the uniform to 16-byte multiples; zero.
    pub _pad: [u32; 3],
}

impl Conv2dParams {
    /// Params of `y = act(conv(x, w) + bias + residual)` on operands at `at` (word offsets).
    pub fn new(s: &Conv2dShape, at: &ConvOperands, act: Activation) -> Result<Self, ParamsError> {
        let mut flags = 0;
        let mut b_off = 0;
        if let Some(b) = at.bias {
            b_off = word("conv bias", b, s.out_c)?;
            flags |= HAS_BIAS;
        }
        let mut res_off = 0;
        if let Some(r) = at.residual {
            res_off = word("conv residual", r, s.output_len())?;
            flags |= HAS_RESIDUAL;
        }
        Ok(Self {
            x_off: word("conv input", at.x, s.input_len())?,
            w_off: word("conv weight", at.w, s.weight_len())?,
            b_off,
            res_off,
            y_off: word("conv output", at.y, s.output_len())?,
            in_c: dim("in_c", s.in_c)?,
            in_h: dim("in_h", s.in_h)?,
            in_w: dim("in_w", s.in_w)?,
            out_c: dim("out_c", s.out_c)?,
            out_h: dim("out_h", s.out_h())?,
            out_w: dim("out_w", s.out_w())?,
            kh: dim("kh", s.kh)?,
            kw: dim("kw", s.kw)?,
            stride: dim("stride", s.stride)?,
            pad: dim("pad", s.pad)?,
            flags,
            act: act_code(act),
            _pad: [0; 3],
        })
    }

    fn shape(&self) -> Conv2dShape {
        Conv2dShape {
            in_c: self.in_c as usize,
            in_h: self.in_h as usize,
            in_w: self.in_w as usize,
            out_c: self.out_c as usize,
            kh: self.kh as usize,
            kw: self.kw as usize,
            stride: self.stride as usize,
            pad: self.pad as usize,
        }
    }
}

/// Workgroup counts of [`WGSL`] for `p` (zero for an empty output).
pub fn dispatch(p: &Conv2dParams) -> [u32; 3] {
    grid(tiles(&p.shape()))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Parses and validates a shader as wgpu would, without a device.
    pub(crate) fn validate(name: &str, src: &str) -> naga::Module {
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        assert!(
            module.entry_points.iter().any(|e| e.name == "main"),
            "{name} has no entry point main"
        );
        module
    }

    /// Bytes of the shader's uniform (its `Params` struct, as naga lays it out).
    pub(crate) fn uniform_size(name: &str, src: &str) -> usize {
        let module = validate(name, src);
        let params = module
            .global_variables
            .iter()
            .find(|(_, g)| g.space == naga::AddressSpace::Uniform)
            .map(|(_, g)| g.ty)
            .unwrap_or_else(|| panic!("{name} has no uniform"));
        module.types[params].inner.size(module.to_ctx()) as usize
    }

    #[test]
    fn conv2d_wgsl_validates() {
        validate("conv2d.wgsl", WGSL);
    }

    #[test]
    fn params_match_the_shader_layout() {
        let size = std::mem::size_of::<Conv2dParams>();
        assert_eq!(size, uniform_size("conv2d.wgsl", WGSL));
        assert_eq!(size % 16, 0);
    }

    #[test]
    fn dispatch_covers_every_tile_and_splits_huge_grids() {
        let s = Conv2dShape {
            in_c: 3,
            in_h: 9,
            in_w: 7,
            out_c: 5,
            kh: 3,
            kw: 3,
            stride: 2,
            pad: 1,
        };
        let at = ConvOperands {
            x: 0,
            w: 1000,
            bias: None,
            residual: None,
            y: 2000,
        };
        let p = Conv2dParams::new(&s, &at, Activation::Relu).unwrap();
        // 5×4 = 20 pixels → 5 tiles of 4; 5 channels → 2 tiles: 10 invocations, 1 group.
        assert_eq!(dispatch(&p), [1, 1, 1]);
        let g = grid(70_000 * u64::from(WORKGROUP));
        assert!(g[0] <= 65_535 && g[1] <= 65_535);
        assert!(u64::from(g[0]) * u64::from(g[1]) >= 70_000);
        assert_eq!(grid(0), [0, 0, 0]);
    }

    #[test]
    fn operands_past_u32_words_are_refused() {
        let s = Conv2dShape {
            in_c: 1,
            in_h: 4,
            in_w: 4,
            out_c: 1,
            kh: 1,
            kw: 1,
            stride: 1,
            pad: 0,
        };
        let at = ConvOperands {
            x: u32::MAX as usize - 3,
            w: 0,
            bias: None,
            residual: None,
            y: 0,
        };
        assert!(matches!(
            Conv2dParams::new(&s, &at, Activation::None),
            Err(ParamsError::TooLarge {
                what: "conv input",
                ..
            })
        ));
    }
}
