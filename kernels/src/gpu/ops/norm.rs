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
pub const ENTRY_LAYER_NORM: &str = "layer_norm";
pub const ENTRY_SOFTMAX: &str = "softmax";
/// Workgroup size of both entry points (`WG`).
pub const WORKGROUP: u32 = 64;

/// Uniform params of [`ENTRY_LAYER_NORM`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LayerNormParams {
    pub rows: u32,
    pub d: u32,
    pub eps: f32,
    pub x_off: u32,
    pub gamma_off: u32,
    pub beta_off: u32,
    pub y_off: u32,
    pub _pad: u32,
}

impl LayerNormParams {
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
    pub rows: u32,
    pub n: u32,
    pub x_off: u32,
    pub y_off: u32,
}

impl SoftmaxParams {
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
    use super::super::linear::naga_check::*;
    use super::*;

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
}
