//! Plan op `Attention`: multi-head scaled dot-product attention on projected Q, K, V, as
//! [`crate::cpu::attention::attention`]: `q [lq, d]`, `k, v [lk, d]`, head `h` is columns
//! `h·dh .. (h+1)·dh` with `dh = d / heads`; `y [lq, d] = softmax(Q_h K_hᵀ / √dh) V_h` per
//! head, no masks. `y` must not overlap `q`, `k` or `v`; `d` a multiple of `heads` (else,
//! as on the CPU, `dh = d / heads` and the last `d mod heads` columns are not attended).
//! With `lk == 0` or `heads == 0` the kernel writes nothing (plans never build those).
//!
//! Flash style, barrier-free: one invocation per (query, head) makes one pass over the
//! keys with a running max and sum (online softmax), accumulating in private memory (64
//! columns per pass; wider heads take one pass per 64 columns); no score matrix, no
//! scratch.

/// The shader (entry point `main`).
pub const WGSL: &str = include_str!("../../wgsl/attention.wgsl");
/// Entry point of [`WGSL`].
pub const ENTRY: &str = "main";
/// Workgroup size (`WG`).
pub const WORKGROUP: u32 = 64;

/// Uniform params of the shader (`AttentionParams`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AttentionParams {
    /// Query rows.
    pub lq: u32,
    /// Key and value rows.
    pub lk: u32,
    /// Model width: columns of q, k, v and y (all heads).
    pub d: u32,
    /// Heads; each attends over `d / heads` columns.
    pub heads: u32,
    /// Word offset of `q [lq, d]`.
    pub q_off: u32,
    /// Word offset of `k [lk, d]`.
    pub k_off: u32,
    /// Word offset of `v [lk, d]`.
    pub v_off: u32,
    /// Word offset of `y [lq, d]`.
    pub y_off: u32,
    /// `1 / √dh`, computed as the CPU kernel does.
    pub scale: f32,
    /// Pads the uniform to 16-byte multiples; zero.
    pub _pad: [u32; 3],
}

impl AttentionParams {
    /// The uniform's bytes.
    pub fn bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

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
    use super::super::linear::check::*;
    use super::*;
    use crate::cpu::attention::attention;
    use crate::gpu::testing::{self, random};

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

    #[test]
    fn equals_the_cpu_on_ragged_shapes() {
        let Some(ctx) = testing::shared() else { return };
        // (lq, lk, d, heads, spread): lq ≠ lk, dh odd, d not a multiple of heads × 4,
        // lq·heads past one workgroup, and peaked scores (the running-max rescale).
        let cases = [
            (1, 1, 4, 1, 1.0),
            (3, 5, 6, 2, 1.0),
            (7, 19, 20, 4, 2.0),
            (10, 85, 24, 8, 1.0),
            (65, 3, 9, 3, 1.0),
            (4, 40, 8, 1, 6.0),
            // dh = 70: two column chunks of the private accumulator.
            (3, 7, 140, 2, 1.0),
        ];
        for (n, (lq, lk, d, heads, spread)) in cases.into_iter().enumerate() {
            let seed = 80 + 3 * n as u32;
            let scaled =
                |len, s| -> Vec<f32> { random(len, s).iter().map(|v| v * spread).collect() };
            let (q, k, v) = (
                scaled(lq * d, seed),
                scaled(lk * d, seed + 1),
                random(lk * d, seed + 2),
            );
            let mut want = vec![0.0; lq * d];
            attention(lq, lk, d, heads, &q, &k, &v, &mut want, &mut []);
            let got = run(ctx, WGSL, ENTRY, &[&q, &k, &v], lq * d, |o, y| {
                let (lq, lk, d, h) = (lq as u32, lk as u32, d as u32, heads as u32);
                let p = AttentionParams::new(lq, lk, d, h, o[0], o[1], o[2], y);
                (p, dispatch(&p))
            });
            assert_close(
                &got,
                &want,
                1e-4,
                &format!("attention {lq}x{lk} d{d} h{heads}"),
            );
        }
    }
}
