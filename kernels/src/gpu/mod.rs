//! The WGSL backend: hand-written compute kernels on wgpu, over one storage buffer per plan.
//!
//! Memory convention (every kernel): binding 0 is `var<storage, read_write> mem:
//! array<u32>` holding the plan's weights then its activation arena; f32 values are stored
//! as their bits (`bitcast<f32>(mem[i])`, exact on every adapter), int8 weights packed 4 per
//! word (byte k = element 4w+k). Binding 1 is the kernel's uniform `Params` (u32/i32/f32
//! scalars, padded to 16 bytes); tensor operands are word offsets (`*_off`) plus shapes.
//! Every kernel's entry point is `main` unless its file names several; a Rust `dispatch`
//! gives the workgroup counts, and every invocation bounds-checks itself.
//!
//! Runtime checks: by default shaders are built with [`wgpu::Device::create_shader_module`],
//! i.e. `ShaderRuntimeChecks::checked()` — wgpu/naga keep their index clamping (bounds
//! checks) and loop bounding. Our kernels bounds-check every invocation themselves, so
//! `create_shader_module_trusted` with `ShaderRuntimeChecks::unchecked()`
//! ([`ShaderChecks::TrustedKernels`], one `unsafe` in `context.rs`) is sound for correct
//! kernels, but a wrong offset in a plan would then read or write outside the buffer; so we
//! keep wgpu's checks on by default, for safety. Measured on lavapipe with
//! `cargo run -p models --example gpu_timing`: no difference beyond the noise of a loaded
//! 2-core VM (tiny observation plan ≈ 8 ms GPU either way); measure again on a real GPU
//! before turning them off.
//!
//! - [`GpuContext`]: the device; [`GpuError`]: every failure, typed.
//! - [`testing`]: the harness kernel tests run through.
//! - [`ops`]: the kernel families (WGSL source, params, dispatch).
//! - [`choose`]: the `--backend auto|cpu|wgpu` decision.

mod backend;
mod context;
pub mod ops;
pub mod testing;

pub use backend::{BackendPref, Choice, CpuReason, UnknownBackend, choose, choose_with};
pub use context::{GpuContext, GpuError, ShaderChecks};
// Re-exported so executors (models::exec_gpu) use exactly this wgpu.
pub use bytemuck;
pub use wgpu;

/// f32 values as the words the kernels store (`bitcast<u32>`).
pub fn f32_words(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Words written by a kernel as f32 values.
pub fn words_f32(w: &[u32]) -> Vec<f32> {
    w.iter().map(|&x| f32::from_bits(x)).collect()
}

/// Validates a WGSL source with naga (no device needed): the check every `.wgsl` file's unit
/// test runs. Errors carry naga's rendered message.
pub fn validate_wgsl(name: &str, wgsl: &str) -> Result<naga::valid::ModuleInfo, GpuError> {
    let module = naga::front::wgsl::parse_str(wgsl).map_err(|e| GpuError::Shader {
        name: name.to_owned(),
        message: e.emit_to_string(wgsl),
    })?;
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .map_err(|e| GpuError::Shader {
        name: name.to_owned(),
        message: e.emit_to_string(wgsl),
    })
}

/// Blocks until `staging` (MAP_READ, the size of `out` in bytes) is mapped after the last
/// submit, copies it into `out` and unmaps it.
pub(crate) fn read_back(
    ctx: &GpuContext,
    staging: &wgpu::Buffer,
    out: &mut [u32],
) -> Result<(), GpuError> {
    let bytes = std::mem::size_of_val(out) as u64;
    let slice = staging.slice(..bytes);
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| GpuError::DeviceLost(e.to_string()))?;
    ctx.check_health()?;
    rx.recv()
        .map_err(|e| GpuError::Map(e.to_string()))?
        .map_err(|e| GpuError::Map(e.to_string()))?;
    {
        let view = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Map(e.to_string()))?;
        out.copy_from_slice(bytemuck::cast_slice(&view));
    }
    staging.unmap();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const DOUBLE: &str = r#"
struct Params { n: u32, x_off: u32, y_off: u32, _pad: u32 }
@group(0) @binding(0) var<storage, read_write> mem: array<u32>;
@group(0) @binding(1) var<uniform> p: Params;
const WG: u32 = 64u;
@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= p.n) { return; }
    mem[p.y_off + i] = bitcast<u32>(2.0 * bitcast<f32>(mem[p.x_off + i]));
}
"#;

    #[test]
    fn words_round_trip_bits() {
        let v = [0.0f32, -0.0, 1.5, f32::MIN_POSITIVE, -3.25e-7];
        let back = words_f32(&f32_words(&v));
        for (a, b) in v.iter().zip(&back) {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }

    #[test]
    fn naga_accepts_a_valid_kernel_and_rejects_a_broken_one() {
        validate_wgsl("double", DOUBLE).unwrap();
        let broken = DOUBLE.replace("bitcast<f32>(mem[p.x_off + i])", "mem[p.x_off + i]");
        assert!(matches!(
            validate_wgsl("broken", &broken),
            Err(GpuError::Shader { .. })
        ));
    }

    /// y = 2x on the device, over a ragged length (not a multiple of the workgroup), and the
    /// words outside the output untouched.
    #[test]
    fn doubles_on_the_device() {
        let Some(ctx) = testing::shared() else { return };
        let n = 203usize;
        let x: Vec<f32> = (0..n).map(|i| i as f32 * 0.37 - 20.0).collect();
        let sentinel = 0xDEAD_BEEFu32;
        let (x_off, y_off) = (3usize, 3 + n + 5);
        let mut mem = vec![sentinel; y_off + n + 7];
        mem[x_off..x_off + n].copy_from_slice(&f32_words(&x));
        let params: [u32; 4] = [n as u32, x_off as u32, y_off as u32, 0];
        testing::run_once(
            ctx,
            DOUBLE,
            "main",
            bytemuck::bytes_of(&params),
            &mut mem,
            [(n as u32).div_ceil(64), 1, 1],
        )
        .unwrap();
        let y = words_f32(&mem[y_off..y_off + n]);
        for (xi, yi) in x.iter().zip(&y) {
            assert_eq!(*yi, 2.0 * xi);
        }
        assert!(mem[..x_off].iter().all(|&w| w == sentinel));
        assert!(mem[x_off + n..y_off].iter().all(|&w| w == sentinel));
        assert!(mem[y_off + n..].iter().all(|&w| w == sentinel));
    }

    #[test]
    fn a_shader_that_does_not_compile_is_a_typed_error() {
        let Some(ctx) = testing::shared() else { return };
        let layout = ctx.kernel_bind_group_layout();
        let err = ctx
            .create_pipeline("broken", "fn main( {", "main", &layout)
            .unwrap_err();
        assert!(matches!(err, GpuError::Shader { .. }), "{err:?}");
    }
}
