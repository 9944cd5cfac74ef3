//! Camera-frame preprocessing (`image.wgsl`): [`crate::cpu::image::resize_normalize`] on
//! the GPU — uint8 HWC RGB, bilinear resize (PyTorch `F.interpolate`, `align_corners =
//! false`, no antialias), /255, per-channel `(v − mean) / std`, f32 `[3, dst_h, dst_w]`.
//!
//! The frame's bytes are packed 4 per word ([`pack_frame`]), byte `l` of word `w` being
//! frame byte `4w + l`. Same operations as the CPU in the same order; GPU division may be
//! off by an ulp or two (WGSL allows 2.5 ulp), so results agree to f32 rounding.

use super::conv::{ParamsError, dim, grid, word};
use crate::cpu::image::ResizeShape;

/// The resize + normalise shader (entry point `main`).
pub const WGSL: &str = include_str!("../../wgsl/image.wgsl");

/// The uniform of [`WGSL`] (`Params` there, field for field).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ResizeParams {
    /// Word offset of the packed frame ([`pack_frame`]).
    pub src_off: u32,
    /// Word offset of the f32 output `[3, dst_h, dst_w]`.
    pub y_off: u32,
    /// Frame rows.
    pub src_h: u32,
    /// Frame columns.
    pub src_w: u32,
    /// Output rows.
    pub dst_h: u32,
    /// Output columns.
    pub dst_w: u32,
    /// `src_h / dst_h` in f32, as the CPU computes it.
    pub scale_y: f32,
    /// `src_w / dst_w` in f32, as the CPU computes it.
    pub scale_x: f32,
    /// Per-channel mean (RGB), subtracted after /255.
    pub mean: [f32; 3],
    /// Per-channel standard deviation (RGB), divided by last.
    pub std: [f32; 3],
    /// Pads the uniform to 16-byte multiples; zero.
    pub _pad: [u32; 2],
}

impl ResizeParams {
    /// Params of one frame at word `src` (packed by [`pack_frame`]) into f32 `[3, dst_h,
    /// dst_w]` at word `y`.
    pub fn new(
        s: &ResizeShape,
        src: usize,
        y: usize,
        mean: [f32; 3],
        std: [f32; 3],
    ) -> Result<Self, ParamsError> {
        let src_words = frame_words(s);
        // The CPU's scale: src_len as f32 / dst_len as f32 (unused when dst_len is 0).
        let scale = |src_len: usize, dst_len: usize| src_len as f32 / dst_len.max(1) as f32;
        Ok(Self {
            src_off: word("camera frame", src, src_words)?,
            y_off: word("normalised image", y, 3 * s.dst_h * s.dst_w)?,
            src_h: dim("src_h", s.src_h)?,
            src_w: dim("src_w", s.src_w)?,
            dst_h: dim("dst_h", s.dst_h)?,
            dst_w: dim("dst_w", s.dst_w)?,
            scale_y: scale(s.src_h, s.dst_h),
            scale_x: scale(s.src_w, s.dst_w),
            mean,
            std,
            _pad: [0; 2],
        })
    }
}

/// Words a packed frame of `s` takes.
pub const fn frame_words(s: &ResizeShape) -> usize {
    (s.src_h * s.src_w * 3).div_ceil(4)
}

/// Packs HWC RGB bytes 4 per word (little-endian lanes, the last word zero padded) into
/// `dst` (at least [`frame_words`] long); allocates nothing, for the per-frame upload.
pub fn pack_frame(src: &[u8], dst: &mut [u32]) {
    for (d, quad) in dst.iter_mut().zip(src.chunks(4)) {
        let mut bytes = [0u8; 4];
        bytes[..quad.len()].copy_from_slice(quad);
        *d = u32::from_le_bytes(bytes);
    }
}

/// Workgroup counts of [`WGSL`] for `p`: one invocation per destination pixel.
pub fn dispatch(p: &ResizeParams) -> [u32; 3] {
    grid(u64::from(p.dst_h) * u64::from(p.dst_w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_wgsl_validates() {
        super::super::conv::tests::validate("image.wgsl", WGSL);
    }

    #[test]
    fn params_match_the_shader_layout() {
        let size = std::mem::size_of::<ResizeParams>();
        assert_eq!(
            size,
            super::super::conv::tests::uniform_size("image.wgsl", WGSL)
        );
        assert_eq!(size % 16, 0);
    }

    #[test]
    fn frames_pack_little_endian_with_a_zero_padded_tail() {
        let s = ResizeShape {
            src_h: 1,
            src_w: 3,
            dst_h: 1,
            dst_w: 1,
        };
        let bytes: Vec<u8> = (1..=9).collect();
        let mut words = vec![u32::MAX; frame_words(&s)];
        pack_frame(&bytes, &mut words);
        assert_eq!(words, [0x0403_0201, 0x0807_0605, 0x0000_0009]);
    }

    #[test]
    fn dispatch_covers_every_pixel() {
        let s = ResizeShape {
            src_h: 48,
            src_w: 64,
            dst_h: 13,
            dst_w: 11,
        };
        let p = ResizeParams::new(&s, 0, 4096, [0.5; 3], [0.25; 3]).unwrap();
        let [x, y, z] = dispatch(&p);
        assert!(u64::from(x * y * z) * 64 >= 13 * 11);
        assert_eq!(p.scale_x, 64.0 / 11.0);
    }
}
