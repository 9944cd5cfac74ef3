//! The test harness every kernel's device test goes through: one shared context per test
//! process, and `run_once` (upload `mem`, one dispatch, read `mem` back). Not a hot path:
//! it creates its buffers and pipeline per call.

use std::sync::{Arc, OnceLock};

use wgpu::util::DeviceExt;

use super::{GpuContext, GpuError, context::error_from_wgpu};

/// Set to `1` (CI, scripts/test.sh) to make a missing adapter a test failure.
pub const REQUIRE_ENV: &str = "MIDMOE_REQUIRE_GPU";

/// The process's context, or `None` when there is no adapter: then this prints a loud
/// `SKIPPED: no GPU adapter` and the caller returns — unless `MIDMOE_REQUIRE_GPU=1`, where
/// this panics (the test fails). Use as `let Some(ctx) = testing::shared() else { return };`.
pub fn shared() -> Option<&'static GpuContext> {
    shared_arc().map(|ctx| &**ctx)
}

/// [`shared`] as the `Arc` executors take.
pub fn shared_arc() -> Option<&'static Arc<GpuContext>> {
    static CONTEXT: OnceLock<Result<Arc<GpuContext>, GpuError>> = OnceLock::new();
    match CONTEXT.get_or_init(|| GpuContext::new().map(Arc::new)) {
        Ok(ctx) => Some(ctx),
        Err(e) => {
            let required = std::env::var(REQUIRE_ENV).is_ok_and(|v| v == "1");
            assert!(!required, "{REQUIRE_ENV}=1 but there is no GPU: {e}");
            eprintln!("SKIPPED: no GPU adapter ({e}); set {REQUIRE_ENV}=1 to make this fail");
            None
        }
    }
}

/// Runs `entry` of `wgsl` once over `mem` (binding 0) with `params` (binding 1; padded to
/// 16 bytes) and `dispatch` workgroups, then reads `mem` back into place.
pub fn run_once(
    ctx: &GpuContext,
    wgsl: &str,
    entry: &str,
    params: &[u8],
    mem: &mut [u32],
    dispatch: [u32; 3],
) -> Result<(), GpuError> {
    let bytes = std::mem::size_of_val(mem) as u64;
    ctx.check_storage_size(bytes)?;
    let device = &ctx.device;
    let layout = ctx.kernel_bind_group_layout();
    let pipeline = ctx.create_pipeline("run_once", wgsl, entry, &layout)?;

    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let storage = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("run_once mem"),
        contents: bytemuck::cast_slice(mem),
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST,
    });
    let mut uniform_bytes = params.to_vec();
    uniform_bytes.resize(params.len().div_ceil(16).max(1) * 16, 0);
    let uniform = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("run_once params"),
        contents: &uniform_bytes,
        usage: wgpu::BufferUsages::UNIFORM,
    });
    let staging = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("run_once readback"),
        size: bytes,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("run_once"),
        layout: &layout,
        entries: &[
            wgpu::BindGroupEntry {
                binding: 0,
                resource: storage.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 1,
                resource: uniform.as_entire_binding(),
            },
        ],
    });
    let mut encoder = device.create_command_encoder(&Default::default());
    {
        let mut pass = encoder.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(dispatch[0], dispatch[1], dispatch[2]);
    }
    encoder.copy_buffer_to_buffer(&storage, 0, &staging, 0, bytes);
    ctx.queue.submit([encoder.finish()]);
    if let Some(e) = pollster::block_on(oom.pop()) {
        return Err(error_from_wgpu("run_once", e));
    }
    if let Some(e) = pollster::block_on(scope.pop()) {
        return Err(error_from_wgpu("run_once", e));
    }
    super::read_back(ctx, &staging, mem)
}

/// Seeded values in [-1, 1) from an LCG: reproducible test data without a dependency.
pub fn random(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1u32 << 23) as f32 - 1.0
        })
        .collect()
}
