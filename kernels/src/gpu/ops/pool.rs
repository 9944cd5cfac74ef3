//! Pooling kernels (`wgsl/pool.wgsl`) for the plan ops `MaxPool2d` (`max_pool2d`) and
//! `GlobalAvgPool` (`global_avg_pool`), NCHW. Semantics equal
//! `kernels::cpu::pool::{max_pool2d, global_avg_pool}`: k×k windows at `stride`, `pad`
//! cells that never win (pad < k), output `(h + 2·pad − k) / stride + 1` per axis; the
//! average sums each channel's `hw` values in order, then divides by `hw`.

use super::groups_1d;

/// The shader (entry points `ENTRY_*`).
pub const WGSL: &str = include_str!("../../wgsl/pool.wgsl");
/// Lanes per workgroup (`WG` in the WGSL).
pub const WG: u32 = 64;

/// Entry point of [`MaxPoolParams`].
pub const ENTRY_MAX_POOL2D: &str = "max_pool2d";
/// Entry point of [`AvgPoolParams`].
pub const ENTRY_GLOBAL_AVG_POOL: &str = "global_avg_pool";

/// Uniform params of [`ENTRY_MAX_POOL2D`]: `x [c, h, w]` → `y [c, oh, ow]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct MaxPoolParams {
    /// Channels.
    pub c: u32,
    /// Input rows.
    pub h: u32,
    /// Input columns.
    pub w: u32,
    /// Window side.
    pub k: u32,
    /// Step between windows, both axes.
    pub stride: u32,
    /// Padding on every side, both axes (< `k`).
    pub pad: u32,
    /// Output height and width (see the module doc).
    pub oh: u32,
    /// Output columns.
    pub ow: u32,
    /// Word offset of `x [c, h, w]`.
    pub x_off: u32,
    /// Word offset of `y [c, oh, ow]`.
    pub y_off: u32,
    /// Pads the uniform to 16-byte multiples; zero.
    pub _pad: [u32; 2],
}

impl MaxPoolParams {
    /// Params with the output size computed; `None` for a window that does not fit or a
    /// zero stride (the plan builder rejects those).
    pub fn new(
        [c, h, w]: [u32; 3],
        k: u32,
        stride: u32,
        pad: u32,
        x_off: u32,
        y_off: u32,
    ) -> Option<Self> {
        if stride == 0 || pad >= k || h + 2 * pad < k || w + 2 * pad < k {
            return None;
        }
        Some(Self {
            c,
            h,
            w,
            k,
            stride,
            pad,
            oh: (h + 2 * pad - k) / stride + 1,
            ow: (w + 2 * pad - k) / stride + 1,
            x_off,
            y_off,
            _pad: [0; 2],
        })
    }
}

/// `[c, hw]` → `[c]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AvgPoolParams {
    /// Channels.
    pub c: u32,
    /// Values per channel: h · w.
    pub hw: u32,
    /// Word offset of `x [c, hw]`.
    pub x_off: u32,
    /// Word offset of `y [c]`.
    pub y_off: u32,
}

/// Workgroups of [`ENTRY_MAX_POOL2D`]: one invocation per output element.
pub fn dispatch_max_pool2d(p: &MaxPoolParams) -> [u32; 3] {
    groups_1d(p.c * p.oh * p.ow, WG)
}
/// Workgroups of [`ENTRY_GLOBAL_AVG_POOL`]: one invocation per channel.
pub fn dispatch_global_avg_pool(p: &AvgPoolParams) -> [u32; 3] {
    groups_1d(p.c, WG)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::pool;
    use crate::gpu::ops::layout_mem;
    use crate::gpu::testing::{self, random};
    use crate::gpu::{validate_wgsl, words_f32};

    #[test]
    fn wgsl_validates() {
        validate_wgsl("pool.wgsl", WGSL).unwrap();
    }

    #[test]
    fn max_pool_equals_the_cpu() {
        let Some(ctx) = testing::shared() else { return };
        // ResNet's stem pool, ragged sizes, stride 1, no padding, a window as big as the image.
        for (c, h, w, k, stride, pad) in [
            (3, 17, 13, 3, 2, 1),
            (5, 9, 11, 2, 2, 0),
            (2, 6, 7, 3, 1, 1),
            (4, 5, 5, 5, 1, 0),
        ] {
            let x = random(c * h * w, (c * h * w) as u32);
            let dims = [c as u32, h as u32, w as u32];
            let (mut mem, offs, y_off) = layout_mem(&[&x], c * h * w);
            let p = MaxPoolParams::new(dims, k as u32, stride as u32, pad as u32, offs[0], y_off)
                .unwrap();
            let n = (p.c * p.oh * p.ow) as usize;
            let before = mem.clone();
            testing::run_once(
                ctx,
                WGSL,
                ENTRY_MAX_POOL2D,
                bytemuck::bytes_of(&p),
                &mut mem,
                dispatch_max_pool2d(&p),
            )
            .unwrap();
            let mut want = vec![0.0; n];
            pool::reference_max_pool2d(c, h, w, k, stride, pad, &x, &mut want);
            let y = y_off as usize;
            assert_eq!(
                words_f32(&mem[y..y + n]),
                want,
                "{c}×{h}×{w} k{k} s{stride} p{pad}"
            );
            assert_eq!(mem[y + n..], before[y + n..]);
        }
        assert!(
            MaxPoolParams::new([1, 2, 2], 3, 1, 3, 0, 0).is_none(),
            "pad ≥ k"
        );
        assert!(
            MaxPoolParams::new([1, 2, 2], 5, 1, 1, 0, 0).is_none(),
            "window too big"
        );
    }

    #[test]
    fn global_avg_pool_equals_the_cpu() {
        let Some(ctx) = testing::shared() else { return };
        for (c, hw) in [(1usize, 1usize), (67, 49), (3, 300)] {
            let x = random(c * hw, hw as u32);
            let (mut mem, offs, y_off) = layout_mem(&[&x], c);
            let p = AvgPoolParams {
                c: c as u32,
                hw: hw as u32,
                x_off: offs[0],
                y_off,
            };
            testing::run_once(
                ctx,
                WGSL,
                ENTRY_GLOBAL_AVG_POOL,
                bytemuck::bytes_of(&p),
                &mut mem,
                dispatch_global_avg_pool(&p),
            )
            .unwrap();
            let mut want = vec![0.0; c];
            pool::global_avg_pool(c, hw, &x, &mut want);
            let y = y_off as usize;
            let got = words_f32(&mem[y..y + c]);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-6 * w.abs().max(1.0), "{g} vs {w}");
            }
        }
    }
}
