//! Plan op `Attention`: multi-head scaled dot-product attention on projected Q, K, V, as
//! [`crate::cpu::attention::attention`]: `q [lq, d]`, `k, v [lk, d]`, head `h` is columns
//! `h·dh .. (h+1)·dh` with `dh = d / heads`; `y [lq, d] = softmax(Q_h K_hᵀ / √dh) V_h` per
//! head, no masks. `y` must not overlap `q`, `k` or `v`; `d` a multiple of `heads`.
//!
//! Flash style, barrier-free: one invocation per (query, head) makes one pass over the
//! keys with a running max and sum (online softmax) and accumulates into its own slice of
//! `y`; no score matrix, no scratch.

/// The shader (entry point `main`).
pub const WGSL: &str = include_str!("../../wgsl/attention.wgsl");
pub const ENTRY: &str = "main";
/// Workgroup size (`WG`).
pub const WORKGROUP: u32 = 64;

/// Uniform params of the shader (`AttentionParams`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AttentionParams {
    pub lq: u32,
    pub lk: u32,
    pub d: u32,
    pub heads: u32,
    pub q_off: u32,
    pub k_off: u32,
    pub v_off: u32,
    pub y_off: u32,
    /// `1 / √dh`, computed as the CPU kernel does.
    pub scale: f32,
    pub _pad: [u32; 3],
}

impl AttentionParams {
    /// Params with the CPU's scale; `heads == 0` gives a kernel that writes nothing.
    pub fn new(
        lq: u32,
        lk: u32,
        d: u32,
        heads: u32,
        q_off: u32,
        k_off: u32,
        v_off: u32,
        y_off: u32,
    ) -> Self {
        let dh = d / heads.max(1);
        Self {
            lq,
            lk,
            d,
            heads,
            q_off,
            k_off,
            v_off,
            y_off,
            scale: 1.0 / (dh as f32).sqrt(),
            _pad: [0; 3],
        }
    }
}

/// One invocation per (query, head).
pub fn dispatch(p: &AttentionParams) -> [u32; 3] {
    [p.lq.saturating_mul(p.heads).div_ceil(WORKGROUP), 1, 1]
}

#[cfg(test)]
mod tests {
    use super::super::linear::naga_check::*;
    use super::*;

    #[test]
    fn shader_validates_and_mirrors_params() {
        let m = validate("attention.wgsl", WGSL);
        assert_mirrors::<AttentionParams>(&m, "AttentionParams");
        assert_entry(&m, ENTRY, [WORKGROUP, 1, 1]);
    }

    #[test]
    fn scale_and_dispatch() {
        let p = AttentionParams::new(10, 85, 256, 8, 0, 0, 0, 0);
        assert_eq!(p.scale, 1.0 / 32f32.sqrt());
        assert_eq!(dispatch(&p), [2, 1, 1]);
        assert_eq!(
            dispatch(&AttentionParams::new(1, 1, 3, 1, 0, 0, 0, 0)),
            [1, 1, 1]
        );
    }
}
