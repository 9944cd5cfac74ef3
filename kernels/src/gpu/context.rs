//! The device every GPU kernel runs on, and the typed errors of the GPU backend.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

/// Why the GPU backend cannot do what was asked.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GpuError {
    /// wgpu found no Vulkan, Metal or DX12 adapter.
    #[error("wgpu found no Vulkan, Metal or DX12 adapter")]
    NoAdapter,
    /// The adapter refused the device request; holds wgpu's message.
    #[error("requesting the device failed: {0}")]
    RequestDevice(String),
    /// A WGSL shader failed to compile.
    #[error("shader {name} failed to compile: {message}")]
    Shader {
        /// The shader's name.
        name: String,
        /// The compiler's message.
        message: String,
    },
    /// wgpu reported a validation error.
    #[error("wgpu rejected {what}: {message}")]
    Validation {
        /// What wgpu rejected.
        what: String,
        /// wgpu's message.
        message: String,
    },
    /// The device ran out of memory.
    #[error("the device is out of memory")]
    OutOfMemory,
    /// The device was lost; holds wgpu's reason.
    #[error("the device was lost: {0}")]
    DeviceLost(String),
    /// Mapping the readback buffer failed; holds wgpu's message.
    #[error("mapping the readback buffer failed: {0}")]
    Map(String),
    /// A buffer is larger than the device allows.
    #[error("a buffer of {bytes} bytes exceeds the device's limit of {limit} bytes")]
    TooLarge {
        /// The buffer's size, in bytes.
        bytes: u64,
        /// The device's limit, in bytes.
        limit: u64,
    },
    /// The GPU backend has no lowering for an op yet.
    #[error("the GPU backend does not lower op {op} yet")]
    Unsupported {
        /// The op's name.
        op: String,
    },
    /// A kernel's params could not be built.
    #[error(transparent)]
    Params(#[from] super::ops::conv::ParamsError),
    /// The device did not finish its work in time.
    #[error("the device did not finish within {seconds} s")]
    Timeout {
        /// How long was waited, in seconds.
        seconds: u64,
    },
    /// Per-kernel timing was asked for, but the adapter has no timestamp queries.
    #[error("the adapter has no timestamp queries, so per-kernel timing is unavailable")]
    NoTimestamps,
}

/// Errors wgpu reported outside an error scope (its default handler would panic), and
/// device loss. Checked after every submit: a flag read, no lock, unless something failed.
#[derive(Debug, Default)]
pub(crate) struct DeviceHealth {
    failed: AtomicBool,
    first: Mutex<Option<GpuError>>,
}

impl DeviceHealth {
    fn record(&self, err: GpuError) {
        let mut first = self.first.lock().unwrap_or_else(PoisonError::into_inner);
        first.get_or_insert(err);
        self.failed.store(true, Ordering::Release);
    }

    /// The first error recorded, if any.
    pub(crate) fn check(&self) -> Result<(), GpuError> {
        if !self.failed.load(Ordering::Acquire) {
            return Ok(());
        }
        let first = self.first.lock().unwrap_or_else(PoisonError::into_inner);
        Err(first
            .clone()
            .unwrap_or(GpuError::DeviceLost("unknown".into())))
    }
}

/// One wgpu device and queue, with what the adapter offers.
pub struct GpuContext {
    /// The device every pipeline and buffer is made on.
    pub device: wgpu::Device,
    /// The queue submissions go to.
    pub queue: wgpu::Queue,
    /// Name, vendor, device type and graphics API of the adapter.
    pub info: wgpu::AdapterInfo,
    /// Features enabled on `device` (a subset of the adapter's).
    pub features: wgpu::Features,
    /// Limits of `device`: the adapter's own, so big plans fit where the hardware allows.
    pub limits: wgpu::Limits,
    pub(crate) health: Arc<DeviceHealth>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.info.name)
            .field("device_type", &self.info.device_type)
            .field("backend", &self.info.backend)
            .finish_non_exhaustive()
    }
}

impl GpuContext {
    /// The best adapter of the primary backends (Vulkan, Metal, DX12; `WGPU_BACKEND`
    /// overrides), lavapipe included. Requests only the optional features the backend uses:
    /// timestamp queries, where the adapter has them, for per-kernel timing.
    pub fn new() -> Result<Self, GpuError> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|_| GpuError::NoAdapter)?;
        let wanted = wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS;
        let features = adapter.features() & wanted;
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("midmoe"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::RequestDevice(e.to_string()))?;
        let health = Arc::new(DeviceHealth::default());
        let on_error = Arc::clone(&health);
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            on_error.record(error_from_wgpu("an operation", e));
        }));
        let on_lost = Arc::clone(&health);
        device.set_device_lost_callback(move |reason, message| {
            on_lost.record(GpuError::DeviceLost(format!("{reason:?}: {message}")));
        });
        Ok(Self {
            device,
            queue,
            info: adapter.get_info(),
            features,
            limits,
            health,
        })
    }

    /// A discrete or integrated GPU — not a CPU adapter such as lavapipe/llvmpipe, and not a
    /// virtual one.
    pub fn is_real_gpu(&self) -> bool {
        matches!(
            self.info.device_type,
            wgpu::DeviceType::DiscreteGpu | wgpu::DeviceType::IntegratedGpu
        )
    }

    /// Errors wgpu reported out of scope, or device loss, since the context was made.
    pub fn check_health(&self) -> Result<(), GpuError> {
        self.health.check()
    }

    /// Fails with [`GpuError::TooLarge`] when one storage buffer of `bytes` does not fit.
    pub fn check_storage_size(&self, bytes: u64) -> Result<(), GpuError> {
        let limit = self
            .limits
            .max_buffer_size
            .min(self.limits.max_storage_buffer_binding_size);
        if bytes > limit {
            Err(GpuError::TooLarge { bytes, limit })
        } else {
            Ok(())
        }
    }

    /// The bind group layout every kernel uses: binding 0 the plan's `array<u32>` storage
    /// buffer (read-write), binding 1 the kernel's uniform params.
    pub fn kernel_bind_group_layout(&self) -> wgpu::BindGroupLayout {
        let entry = |binding, ty| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        self.device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("midmoe kernel"),
                entries: &[
                    entry(0, wgpu::BufferBindingType::Storage { read_only: false }),
                    entry(1, wgpu::BufferBindingType::Uniform),
                ],
            })
    }

    /// Compiles `wgsl` and builds the compute pipeline for `entry` on `layout`, with wgpu's
    /// runtime checks on (see the module doc). Compile and validation errors come back typed.
    pub fn create_pipeline(
        &self,
        name: &str,
        wgsl: &str,
        entry: &str,
        layout: &wgpu::BindGroupLayout,
    ) -> Result<wgpu::ComputePipeline, GpuError> {
        self.create_pipeline_with(name, wgsl, entry, layout, ShaderChecks::Checked)
    }

    /// [`create_pipeline`](Self::create_pipeline) with the runtime checks chosen.
    pub fn create_pipeline_with(
        &self,
        name: &str,
        wgsl: &str,
        entry: &str,
        layout: &wgpu::BindGroupLayout,
        checks: ShaderChecks,
    ) -> Result<wgpu::ComputePipeline, GpuError> {
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let desc = wgpu::ShaderModuleDescriptor {
            label: Some(name),
            source: wgpu::ShaderSource::Wgsl(wgsl.into()),
        };
        let module = match checks {
            ShaderChecks::Checked => self.device.create_shader_module(desc),
            // SAFETY: `ShaderChecks::TrustedKernels` is only for this crate's kernels, which
            // bounds-check every invocation against their params and loop over bounded
            // ranges (no infinite loops, no ray queries); the executor derives every offset
            // and shape from a plan whose shapes `PlanBuilder` checked and sizes the buffer
            // from that plan, so no access leaves the binding.
            ShaderChecks::TrustedKernels => unsafe {
                self.device
                    .create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
            },
        };
        let pipeline_layout = self
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(name),
                bind_group_layouts: &[Some(layout)],
                immediate_size: 0,
            });
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(name),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            });
        match pollster::block_on(scope.pop()) {
            None => Ok(pipeline),
            Some(e) => Err(GpuError::Shader {
                name: format!("{name}::{entry}"),
                message: e.to_string(),
            }),
        }
    }
}

/// Which runtime checks wgpu compiles into a shader (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ShaderChecks {
    /// `ShaderRuntimeChecks::checked()`: index clamping and loop bounding. The default.
    #[default]
    Checked,
    /// `ShaderRuntimeChecks::unchecked()` through `create_shader_module_trusted`: for the
    /// crate's own kernels only, which bounds-check themselves (measurement; see the doc).
    TrustedKernels,
}

/// A wgpu error as a [`GpuError`]; `what` names the operation for validation errors.
pub(crate) fn error_from_wgpu(what: &str, e: wgpu::Error) -> GpuError {
    match e {
        wgpu::Error::OutOfMemory { .. } => GpuError::OutOfMemory,
        other => GpuError::Validation {
            what: what.to_owned(),
            message: other.to_string(),
        },
    }
}
