//! Plan op `LayerNorm` and row softmax, as [`crate::cpu::norm`]:
//! - [`ENTRY_LAYER_NORM`]: over the last dimension of `x [rows, d]`,
//!   `y = (x − mean) / √(var + eps) · gamma + beta` with a two-pass mean and biased
//!   variance (PyTorch); `gamma, beta [d]`; `y` must not overlap `x`.
//! - [`ENTRY_SOFTMAX`]: max-subtracted softmax of each row of `x [rows, n]` into `y`
//!   (in place when `y_off == x_off`, like `softmax_rows`).
//!
//! One invocation per row, barrier-free (rows are tokens: tens, not thousands).

/// The shader (both entry points).
pub const WGSL: &str = include_str!("../../wgsl/norm.wgsl");
/// Entry point of LayerNorm ([`LayerNormParams`]).
pub const ENTRY_LAYER_NORM: &str = "layer_norm";
/// Entry point of row softmax ([`SoftmaxParams`]).
pub const ENTRY_SOFTMAX: &str = "softmax";
/// Workgroup size of both entry points (`WG`).
pub const WORKGROUP: u32 = 64;

/// Uniform params of [`ENTRY_LAYER_NORM`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LayerNormParams {
    /// Rows of `x` and `y`.
    pub rows: u32,
    /// Row length, the normalised dimension.
    pub d: u32,
    /// Added to the variance before the square root.
    pub eps: f32,
    /// Word offset of `x [rows, d]`.
    pub x_off: u32,
    /// Word offset of `gamma [d]`.
    pub gamma_off: u32,
    /// Word offset of `beta [d]`.
    pub beta_off: u32,
    /// Word offset of `y [rows, d]` (must not overlap `x`).
    pub y_off: u32,
    /// Pads the uniform to 16-byte multiples; zero.
    pub _pad: u32,
}

impl LayerNormParams {
    /// The uniform's bytes.
    pub fn bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

    /// LayerNorm of `rows` rows of `d` values with `eps`; offsets in u32 words of the plan's
    /// buffer.
    pub fn new(
        rows: u32,
        d: u32,
        eps: f32,
        x_off: u32,
        gamma_off: u32,
        beta_off: u32,
        y_off: u32,
    ) -> Self {
        Self {
            rows,
            d,
            eps,
            x_off,
            gamma_off,
            beta_off,
            y_off,
            _pad: 0,
        }
    }
}

/// Uniform params of [`ENTRY_SOFTMAX`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct SoftmaxParams {
    /// Rows.
    pub rows: u32,
    /// Row length.
    pub n: u32,
    /// Word offset of `x [rows, n]`.
    pub x_off: u32,
    /// Word offset of `y [rows, n]` (may equal `x_off`).
    pub y_off: u32,
}

impl SoftmaxParams {
    /// The uniform's bytes.
    pub fn bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

    /// Softmax of `rows` rows of `n` values; offsets in u32 words of the plan's buffer.
    pub fn new(rows: u32, n: u32, x_off: u32, y_off: u32) -> Self {
        Self {
            rows,
            n,
            x_off,
            y_off,
        }
    }
}

/// One invocation per row.
pub fn dispatch_layer_norm(p: &LayerNormParams) -> [u32; 3] {
    [p.rows.div_ceil(WORKGROUP), 1, 1]
}

/// One invocation per row.
pub fn dispatch_softmax(p: &SoftmaxParams) -> [u32; 3] {
    [p.rows.div_ceil(WORKGROUP), 1, 1]
}

#[cfg(test)]
mod tests {
    use super::super::linear::check::*;
    use super::*;
    use crate::cpu::norm::{layer_norm, softmax_rows};
    use crate::gpu::testing::{self, random};
    use crate::gpu::{f32_words, words_f32};

    #[test]
    fn shader_validates_and_mirrors_params() {
        let m = validate("norm.wgsl", WGSL);
        assert_mirrors::<LayerNormParams>(&m, "LayerNormParams");
        assert_mirrors::<SoftmaxParams>(&m, "SoftmaxParams");
        assert_entry(&m, ENTRY_LAYER_NORM, [WORKGROUP, 1, 1]);
        assert_entry(&m, ENTRY_SOFTMAX, [WORKGROUP, 1, 1]);
    }

    #[test]
    fn dispatch_covers_every_row() {
        for rows in [1, 63, 64, 65, 1000] {
            let [x, ..] = dispatch_softmax(&SoftmaxParams::new(rows, 3, 0, 0));
            assert!(x * WORKGROUP >= rows && (x - 1) * WORKGROUP < rows);
            let p = LayerNormParams::new(rows, 3, 1e-5, 0, 0, 0, 0);
            assert_eq!(dispatch_layer_norm(&p), [x, 1, 1]);
        }
    }

    #[test]
    fn layer_norm_equals_the_cpu() {
        let Some(ctx) = testing::shared() else { return };
        for (n, (rows, d)) in [(1, 1), (3, 5), (2, 37), (70, 64)].into_iter().enumerate() {
            let seed = 40 + 3 * n as u32;
            // An offset mean, so the two-pass variance matters.
            let x: Vec<f32> = random(rows * d, seed)
                .iter()
                .map(|v| 3.0 * v + 2.0)
                .collect();
            let (g, b) = (random(d, seed + 1), random(d, seed + 2));
            let mut want = vec![0.0; rows * d];
            layer_norm(rows, d, 1e-5, &x, &g, &b, &mut want);
            let got = run(
                ctx,
                WGSL,
                ENTRY_LAYER_NORM,
                &[&x, &g, &b],
                rows * d,
                |o, y| {
                    let p = LayerNormParams::new(rows as u32, d as u32, 1e-5, o[0], o[1], o[2], y);
                    (p, dispatch_layer_norm(&p))
                },
            );
            assert_close(&got, &want, 1e-4, &format!("layer_norm {rows}x{d}"));
        }
    }

    #[test]
    fn softmax_equals_the_cpu_out_of_place_and_in_place() {
        let Some(ctx) = testing::shared() else { return };
        for (n, (rows, len)) in [(1, 1), (3, 17), (70, 5), (2, 130)].into_iter().enumerate() {
            let x: Vec<f32> = random(rows * len, 60 + n as u32)
                .iter()
                .map(|v| 8.0 * v)
                .collect();
            let mut want = x.clone();
            softmax_rows(rows, len, &mut want);
            let (r, l) = (rows as u32, len as u32);
            let got = run(ctx, WGSL, ENTRY_SOFTMAX, &[&x], rows * len, |o, y| {
                let p = SoftmaxParams::new(r, l, o[0], y);
                (p, dispatch_softmax(&p))
            });
            assert_close(&got, &want, 1e-5, &format!("softmax {rows}x{len}"));

            let mut mem = vec![0x7FC0_BEEF; 3];
            mem.extend(f32_words(&x));
            mem.extend([0x7FC0_BEEF; 3]);
            let before = mem.clone();
            let p = SoftmaxParams::new(r, l, 3, 3);
            let params = bytemuck::bytes_of(&p);
            testing::run_once(
                ctx,
                WGSL,
                ENTRY_SOFTMAX,
                params,
                &mut mem,
                dispatch_softmax(&p),
            )
            .unwrap();
            let end = 3 + rows * len;
            assert_close(&words_f32(&mem[3..end]), &want, 1e-5, "softmax in place");
            assert_eq!((&mem[..3], &mem[end..]), (&before[..3], &before[end..]));
        }
    }
}
