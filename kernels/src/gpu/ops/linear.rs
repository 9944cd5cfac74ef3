//! Plan op `Linear` (and a standalone GELU): `y[r, o] = act(Σᵢ x[r, i] · w[o, i] + b[o])`,
//! `x [rows, inp]`, `w [out, inp]` (PyTorch layout), `b [out]`, `y [rows, out]`, the same
//! as [`crate::cpu::linear::linear`] with its fused [`Activation`] (GELU is the exact, erf
//! form with the CPU's erf fit). `y` must not overlap `x`, `w` or `b`.
//!
//! Two entry points with one params struct, chosen at lowering ([`LinearVariant`]):
//! [`ENTRY_REGS`] is barrier-free (each invocation a 4×8 output block in registers), the
//! one for CPU adapters such as lavapipe where barriers are very slow; [`ENTRY_TILED`]
//! shares 64×16 slabs of `x` and `w` in workgroup memory, for real GPUs.
//! [`ENTRY_GELU`] is elementwise `y[i] = gelu(x[i])` with [`GeluParams`] (in place allowed).

use super::groups_1d;
use crate::cpu::Activation;

/// The shader (all three entry points).
pub const WGSL: &str = include_str!("../../wgsl/linear.wgsl");
/// Entry point of the barrier-free variant ([`LinearVariant::Registers`]).
pub const ENTRY_REGS: &str = "linear_regs";
/// Entry point of the workgroup-tiled variant ([`LinearVariant::Tiled`]).
pub const ENTRY_TILED: &str = "linear_tiled";
/// Entry point of elementwise GELU ([`GeluParams`]).
pub const ENTRY_GELU: &str = "gelu";

/// Workgroup size of the 1-D entry points (`WG` in the shader).
pub const WORKGROUP: u32 = 64;
/// Rows of one invocation's output block (`TILE`), and outputs per invocation of
/// [`ENTRY_TILED`] (a 4×4 block).
pub const TILE: u32 = 4;
/// Outputs of one invocation of [`ENTRY_REGS`] (`REGS_OUTS`: a 4×8 block).
pub const REGS_OUTS: u32 = 8;
/// Output tile of one workgroup of [`ENTRY_TILED`], per side (`BM`).
pub const TILED_BLOCK: u32 = 64;

/// Uniform params of [`ENTRY_REGS`] and [`ENTRY_TILED`] (`LinearParams` in the shader).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LinearParams {
    /// Rows of `x` and `y`.
    pub rows: u32,
    /// Input features: columns of `x` and `w`.
    pub inp: u32,
    /// Output features: rows of `w`, columns of `y`.
    pub out: u32,
    /// Word offset of `x [rows, inp]`.
    pub x_off: u32,
    /// Word offset of `w [out, inp]`.
    pub w_off: u32,
    /// Word offset of `b [out]`.
    pub b_off: u32,
    /// Word offset of `y [rows, out]`.
    pub y_off: u32,
    /// 0: no bias (`b_off` unused).
    pub has_bias: u32,
    /// [`activation_code`].
    pub act: u32,
    /// Pads the uniform to 16-byte multiples; zero.
    pub _pad: [u32; 3],
}

impl LinearParams {
    /// The uniform's bytes.
    pub fn bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

    /// Params for `y = act(x Wᵀ + b)`; offsets in u32 words of the plan's buffer.
    pub fn new(
        rows: u32,
        inp: u32,
        out: u32,
        x_off: u32,
        w_off: u32,
        b_off: Option<u32>,
        act: Activation,
        y_off: u32,
    ) -> Self {
        Self {
            rows,
            inp,
            out,
            x_off,
            w_off,
            b_off: b_off.unwrap_or(0),
            y_off,
            has_bias: u32::from(b_off.is_some()),
            act: activation_code(act),
            _pad: [0; 3],
        }
    }
}

/// The shader's code for a fused activation.
pub const fn activation_code(act: Activation) -> u32 {
    match act {
        Activation::None => 0,
        Activation::Relu => 1,
        Activation::Gelu => 2,
    }
}

/// Which linear entry point a plan is lowered to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinearVariant {
    /// Barrier-free register blocks ([`ENTRY_REGS`]).
    Registers,
    /// Workgroup-memory tiles ([`ENTRY_TILED`]).
    Tiled,
}

impl LinearVariant {
    /// Tiles on a real GPU, register blocks on CPU adapters (lavapipe, SwiftShader).
    pub fn for_adapter(is_real_gpu: bool) -> Self {
        if is_real_gpu {
            Self::Tiled
        } else {
            Self::Registers
        }
    }

    /// The shader entry point of this variant.
    pub fn entry(self) -> &'static str {
        match self {
            Self::Registers => ENTRY_REGS,
            Self::Tiled => ENTRY_TILED,
        }
    }

    /// Workgroups of this variant for `p`.
    pub fn dispatch(self, p: &LinearParams) -> [u32; 3] {
        match self {
            Self::Registers => dispatch_regs(p),
            Self::Tiled => dispatch_tiled(p),
        }
    }
}

/// Workgroups of [`ENTRY_REGS`]: x over 8-wide output blocks, y over 4-row blocks.
pub fn dispatch_regs(p: &LinearParams) -> [u32; 3] {
    [
        p.out.div_ceil(REGS_OUTS).div_ceil(WORKGROUP),
        p.rows.div_ceil(TILE),
        1,
    ]
}

/// Workgroups of [`ENTRY_TILED`]: one per 64×64 output tile.
pub fn dispatch_tiled(p: &LinearParams) -> [u32; 3] {
    [p.out.div_ceil(TILED_BLOCK), p.rows.div_ceil(TILED_BLOCK), 1]
}

/// Uniform params of [`ENTRY_GELU`] (`GeluParams` in the shader).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GeluParams {
    /// Elements.
    pub n: u32,
    /// Word offset of `x`.
    pub x_off: u32,
    /// May equal `x_off`.
    pub y_off: u32,
    /// Pads the uniform to 16 bytes; zero.
    pub _pad: u32,
}

impl GeluParams {
    /// The uniform's bytes.
    pub fn bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

    /// GELU of `n` elements at word `x_off` into word `y_off`.
    pub fn new(n: u32, x_off: u32, y_off: u32) -> Self {
        Self {
            n,
            x_off,
            y_off,
            _pad: 0,
        }
    }
}

/// Workgroups of [`ENTRY_GELU`]: one invocation per element.
pub fn dispatch_gelu(p: &GeluParams) -> [u32; 3] {
    dispatch_elementwise(p.n)
}

/// One invocation per element (2-D past 65 535 workgroups, as [`groups_1d`]).
pub fn dispatch_elementwise(n: u32) -> [u32; 3] {
    groups_1d(n, WORKGROUP)
}

/// Checks shared by the transformer kernel families' unit tests: naga (no device) and a
/// device run through `gpu::testing`.
#[cfg(test)]
pub(crate) mod check {
    use crate::gpu::ops::layout_mem;
    use crate::gpu::{GpuContext, testing, words_f32};
    use naga::valid::{Capabilities, ValidationFlags, Validator};

    /// Parses and validates `src` with every check and no optional capability.
    pub fn validate(name: &str, src: &str) -> naga::Module {
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        Validator::new(ValidationFlags::all(), Capabilities::empty())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}: {e:?}"));
        module
    }

    /// The shader's struct `name` has the Rust mirror's size and only 4-byte members.
    pub fn assert_mirrors<T>(module: &naga::Module, name: &str) {
        let (members, span) = module
            .types
            .iter()
            .find_map(|(_, ty)| match &ty.inner {
                naga::TypeInner::Struct { members, span } if ty.name.as_deref() == Some(name) => {
                    Some((members.len(), *span))
                }
                _ => None,
            })
            .unwrap_or_else(|| panic!("no struct {name}"));
        assert_eq!(span as usize, std::mem::size_of::<T>(), "{name} size");
        assert_eq!(
            span as usize,
            4 * members,
            "{name}: every member is 4 bytes"
        );
        assert_eq!(span % 16, 0, "{name}: uniform size multiple of 16");
    }

    /// Entry point `entry` exists with workgroup size `size`.
    pub fn assert_entry(module: &naga::Module, entry: &str, size: [u32; 3]) {
        let ep = module
            .entry_points
            .iter()
            .find(|e| e.name == entry)
            .unwrap_or_else(|| panic!("no entry point {entry}"));
        assert_eq!(ep.workgroup_size, size, "{entry}");
    }

    /// Lays `inputs` out with sentinels around them and `out_len` output words, runs
    /// `entry` with the params `make(input offsets, y_off)` returns, asserts no word
    /// outside the output changed, and returns the output.
    pub fn run<P: bytemuck::Pod>(
        ctx: &GpuContext,
        wgsl: &str,
        entry: &str,
        inputs: &[&[f32]],
        out_len: usize,
        make: impl FnOnce(&[u32], u32) -> (P, [u32; 3]),
    ) -> Vec<f32> {
        let (mut mem, offs, y_off) = layout_mem(inputs, out_len);
        let before = mem.clone();
        let (params, groups) = make(&offs, y_off);
        testing::run_once(
            ctx,
            wgsl,
            entry,
            bytemuck::bytes_of(&params),
            &mut mem,
            groups,
        )
        .unwrap_or_else(|e| panic!("{entry}: {e}"));
        let (y, end) = (y_off as usize, y_off as usize + out_len);
        assert_eq!(mem[..y], before[..y], "{entry}: inputs untouched");
        assert_eq!(
            mem[end..],
            before[end..],
            "{entry}: nothing past the output"
        );
        words_f32(&mem[y..end])
    }

    /// `|got − want| ≤ rel · max(|want|∞, 1e-3)` everywhere (NaN fails).
    pub fn assert_close(got: &[f32], want: &[f32], rel: f32, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        let scale = want.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= rel * scale, "{what} [{i}]: {g} vs {w}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::check::*;
    use super::*;
    use crate::cpu::{elementwise, linear::linear};
    use crate::gpu::testing::{self, random};

    #[test]
    fn shader_validates_and_mirrors_params() {
        let m = validate("linear.wgsl", WGSL);
        assert_mirrors::<LinearParams>(&m, "LinearParams");
        assert_mirrors::<GeluParams>(&m, "GeluParams");
        assert_entry(&m, ENTRY_REGS, [WORKGROUP, 1, 1]);
        assert_entry(&m, ENTRY_GELU, [WORKGROUP, 1, 1]);
        let side = TILED_BLOCK / TILE;
        assert_entry(&m, ENTRY_TILED, [side, side, 1]);
    }

    #[test]
    fn dispatch_covers_ragged_shapes() {
        for (rows, out) in [(1, 1), (5, 7), (4, 256), (81, 1024), (130, 257)] {
            let p = LinearParams::new(rows, 3, out, 0, 0, None, Activation::None, 0);
            let [gx, gy, gz] = dispatch_regs(&p);
            assert!(gx * WORKGROUP * REGS_OUTS >= out && (gx - 1) * WORKGROUP * REGS_OUTS < out);
            assert!(gy * TILE >= rows && (gy - 1) * TILE < rows);
            assert_eq!(gz, 1);
            let [tx, ty, _] = dispatch_tiled(&p);
            assert!(tx * TILED_BLOCK >= out && (tx - 1) * TILED_BLOCK < out);
            assert!(ty * TILED_BLOCK >= rows && (ty - 1) * TILED_BLOCK < rows);
        }
    }

    #[test]
    fn params_encode_bias_and_activation() {
        let p = LinearParams::new(2, 3, 4, 10, 20, Some(30), Activation::Gelu, 40);
        assert_eq!((p.has_bias, p.b_off, p.act), (1, 30, 2));
        let p = LinearParams::new(2, 3, 4, 10, 20, None, Activation::Relu, 40);
        assert_eq!((p.has_bias, p.act), (0, 1));
        assert_eq!(LinearVariant::for_adapter(false).entry(), ENTRY_REGS);
        assert_eq!(LinearVariant::for_adapter(true).entry(), ENTRY_TILED);
    }

    #[test]
    fn both_variants_equal_the_cpu_on_ragged_shapes() {
        let Some(ctx) = testing::shared() else { return };
        let acts = [Activation::None, Activation::Relu, Activation::Gelu];
        // Not multiples of the 4×4 blocks, the 64×64 tiles or the depth slab of 16.
        let shapes = [
            (1, 1, 1),
            (5, 7, 3),
            (9, 13, 17),
            (4, 64, 8),
            (3, 33, 70),
            (70, 20, 5),
            (66, 40, 67),
        ];
        for (n, &(rows, inp, out)) in shapes.iter().enumerate() {
            let x = random(rows * inp, 10 + n as u32);
            let w = random(out * inp, 20 + n as u32);
            let b = random(out, 30 + n as u32);
            for (bias, act) in [(true, acts[n % 3]), (false, acts[(n + 1) % 3])] {
                let mut want = vec![0.0; rows * out];
                linear(
                    rows,
                    inp,
                    out,
                    &x,
                    &w,
                    bias.then_some(&b[..]),
                    act,
                    &mut want,
                );
                for variant in [LinearVariant::Registers, LinearVariant::Tiled] {
                    let got = run(
                        ctx,
                        WGSL,
                        variant.entry(),
                        &[&x, &w, &b],
                        rows * out,
                        |o, y| {
                            let bias = bias.then_some(o[2]);
                            let (r, i, u) = (rows as u32, inp as u32, out as u32);
                            let p = LinearParams::new(r, i, u, o[0], o[1], bias, act, y);
                            (p, variant.dispatch(&p))
                        },
                    );
                    let what = format!("{variant:?} {rows}x{inp}x{out} bias {bias} {act:?}");
                    assert_close(&got, &want, 1e-4, &what);
                }
            }
        }
    }

    #[test]
    fn gelu_equals_the_cpu() {
        let Some(ctx) = testing::shared() else { return };
        for n in [1usize, 67, 1000] {
            let x: Vec<f32> = random(n, 7).iter().map(|v| v * 6.0).collect();
            let want: Vec<f32> = x.iter().map(|&v| elementwise::gelu(v)).collect();
            let got = run(ctx, WGSL, ENTRY_GELU, &[&x], n, |o, y| {
                let p = GeluParams::new(n as u32, o[0], y);
                (p, dispatch_gelu(&p))
            });
            assert_close(&got, &want, 1e-5, &format!("gelu n {n}"));
        }
    }
}
