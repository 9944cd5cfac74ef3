//! Plan op `Conv2dInt8` on the GPU: [`crate::cpu::conv::int8::conv2d_int8`]'s arithmetic, with
//! int32 accumulators equal to the CPU's bit for bit (see the header of
//! `conv2d_int8.wgsl`): per-output-channel symmetric int8 weights, the input quantised per
//! tensor to 7 bits with a zero point ([`ActivationQuant`]), `dot4I8Packed`, then
//! `f32(acc − zp·row_sum[c]) · (x_scale · w_scale[c]) + bias + residual` and the activation.
//!
//! The weights travel as one block of words ([`pack_int8_weights`]), uploaded with the
//! plan's weights; [`Int8Block`] says where its parts are.

use super::{ConvOperands, HAS_BIAS, HAS_RESIDUAL, ParamsError, act_code, dim, grid, tiles, word};
use crate::cpu::Activation;
use crate::cpu::conv::Conv2dShape;
use crate::cpu::conv::int8::{ActivationQuant, QuantizedWeights};

/// The int8 convolution shader (entry point `main`).
pub const WGSL: &str = include_str!("../../../wgsl/conv2d_int8.wgsl");

/// Layout of a packed int8 weight block, in words from its start:
/// `[out_c × k_words]` packed weights (row `c`, word `j` = elements `4j..4j+3` of row `c`
/// of [`QuantizedWeights::data`], byte `l` = element `4j + l`, two's complement), then
/// `out_c` f32 scales (as bits), then `out_c` i32 row sums (as bits).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Int8Block {
    /// Words per output channel: `k_padded / 4`.
    pub k_words: usize,
    /// Word where the `out_c` f32 scales start.
    pub scales_at: usize,
    /// Word where the `out_c` i32 row sums start.
    pub row_sums_at: usize,
    /// Words of the whole block.
    pub len: usize,
}

impl Int8Block {
    /// The layout of `w`'s block.
    pub const fn of(w: &QuantizedWeights) -> Self {
        let k_words = w.k_padded.div_ceil(4);
        let scales_at = w.out_c * k_words;
        Self {
            k_words,
            scales_at,
            row_sums_at: scales_at + w.out_c,
            len: scales_at + 2 * w.out_c,
        }
    }
}

/// The block [`WGSL`] reads for `w` (layout: [`Int8Block`]); the executor uploads it with
/// the plan's weights and passes its offset as [`ConvOperands::w`].
pub fn pack_int8_weights(w: &QuantizedWeights) -> Vec<u32> {
    let layout = Int8Block::of(w);
    let mut words = vec![0u32; layout.len];
    for c in 0..w.out_c {
        let row = w
            .data
            .get(c * w.k_padded..(c + 1) * w.k_padded)
            .unwrap_or(&[]);
        let dst = &mut words[c * layout.k_words..(c + 1) * layout.k_words];
        for (d, quad) in dst.iter_mut().zip(row.chunks(4)) {
            let mut bytes = [0u8; 4];
            for (b, &v) in bytes.iter_mut().zip(quad) {
                *b = v as u8;
            }
            *d = u32::from_le_bytes(bytes);
        }
    }
    for (d, s) in words[layout.scales_at..].iter_mut().zip(&w.scales) {
        *d = s.to_bits();
    }
    for (d, s) in words[layout.row_sums_at..].iter_mut().zip(&w.row_sums) {
        *d = *s as u32;
    }
    words
}

/// The uniform of [`WGSL`] (`Params` there, field for field).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Conv2dInt8Params {
    /// Word offset of the f32 input `[in_c, in_h, in_w]` (quantised in the shader).
    pub x_off: u32,
    /// Word offset of the packed weights (the start of the [`Int8Block`]).
    pub w_off: u32,
    /// Word offset of the per-channel weight scales.
    pub scales_off: u32,
    /// Word offset of the per-channel weight row sums.
    pub row_sums_off: u32,
    /// Word offset of the bias `[out_c]` (unused without `flags` bit 0).
    pub b_off: u32,
    /// Word offset of the residual (unused without `flags` bit 1).
    pub res_off: u32,
    /// Word offset of the f32 output `[out_c, out_h, out_w]`.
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
    /// Words per weight row ([`Int8Block::k_words`]).
    pub k_words: u32,
    /// Bit 0: bias present; bit 1: residual present.
    pub flags: u32,
    /// 0 none, 1 ReLU, 2 GELU.
    pub act: u32,
    /// `1 / aq.scale` in f32, as the CPU's `quantize_input` computes it.
    pub x_inv_scale: f32,
    /// Real value of one input quantisation step ([`ActivationQuant::scale`]).
    pub x_scale: f32,
    /// The input's zero point ([`ActivationQuant::zero_point`]).
    pub zero_point: u32,
    /// Always 1.0 (see the shader: keeps `x · inv_scale` from being contracted into an FMA).
    pub unit: f32,
}

impl Conv2dInt8Params {
    /// Params of the int8 conv of `s` with `w` (packed at `at.w` by [`pack_int8_weights`])
    /// and the input quantised with `aq`.
    pub fn new(
        s: &Conv2dShape,
        w: &QuantizedWeights,
        aq: ActivationQuant,
        at: &ConvOperands,
        act: Activation,
    ) -> Result<Self, ParamsError> {
        if w.out_c != s.out_c || w.k != s.depth() || w.k_padded < w.k {
            return Err(ParamsError::WeightsMismatch {
                out_c: w.out_c,
                k: w.k,
                k_padded: w.k_padded,
                want_out_c: s.out_c,
                want_k: s.depth(),
            });
        }
        let block = Int8Block::of(w);
        let w_off = word("int8 conv weights", at.w, block.len)?;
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
            w_off,
            scales_off: w_off + block.scales_at as u32,
            row_sums_off: w_off + block.row_sums_at as u32,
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
            k_words: dim("k_words", block.k_words)?,
            flags,
            act: act_code(act),
            x_inv_scale: 1.0 / aq.scale,
            x_scale: aq.scale,
            zero_point: u32::from(aq.zero_point),
            unit: 1.0,
        })
    }
}

/// Workgroup counts of [`WGSL`] for `p` (zero for an empty output).
pub fn dispatch(p: &Conv2dInt8Params) -> [u32; 3] {
    grid(tiles(&Conv2dShape {
        in_c: p.in_c as usize,
        in_h: p.in_h as usize,
        in_w: p.in_w as usize,
        out_c: p.out_c as usize,
        kh: p.kh as usize,
        kw: p.kw as usize,
        stride: p.stride as usize,
        pad: p.pad as usize,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conv2d_int8_wgsl_validates() {
        super::super::tests::validate("conv2d_int8.wgsl", WGSL);
    }

    #[test]
    fn params_match_the_shader_layout() {
        let size = std::mem::size_of::<Conv2dInt8Params>();
        assert_eq!(
            size,
            super::super::tests::uniform_size("conv2d_int8.wgsl", WGSL)
        );
        assert_eq!(size % 16, 0);
    }

    #[test]
    fn packing_is_little_endian_along_k_with_scales_and_row_sums_after() {
        let w: Vec<f32> = (0..2 * 5).map(|i| i as f32 - 4.5).collect();
        let q = QuantizedWeights::quantize(&w, 2, 5);
        let words = pack_int8_weights(&q);
        let block = Int8Block::of(&q);
        assert_eq!(words.len(), block.len);
        for c in 0..2 {
            for e in 0..q.k_padded {
                let word = words[c * block.k_words + e / 4];
                let lane = (word >> (8 * (e % 4))) as u8 as i8;
                assert_eq!(lane, q.data[c * q.k_padded + e], "channel {c} element {e}");
            }
            assert_eq!(f32::from_bits(words[block.scales_at + c]), q.scales[c]);
            assert_eq!(words[block.row_sums_at + c] as i32, q.row_sums[c]);
        }
    }

    #[test]
    fn weights_of_another_shape_are_refused() {
        let q = QuantizedWeights::quantize(&[0.5; 2 * 9], 2, 9);
        let s = Conv2dShape {
            in_c: 2,
            in_h: 5,
            in_w: 5,
            out_c: 2,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
        };
        let at = ConvOperands {
            x: 0,
            w: 100,
            bias: None,
            residual: None,
            y: 200,
        };
        let aq = ActivationQuant::from_range(-1.0, 1.0);
        assert!(matches!(
            Conv2dInt8Params::new(&s, &q, aq, &at, Activation::None),
            Err(ParamsError::WeightsMismatch { .. })
        ));
        let s1 = Conv2dShape { in_c: 1, ..s };
        let p = Conv2dInt8Params::new(&s1, &q, aq, &at, Activation::None).unwrap();
        assert_eq!(p.scales_off, 100 + 2 * (q.k_padded as u32 / 4));
        assert_eq!(p.row_sums_off, p.scales_off + 2);
    }
}
