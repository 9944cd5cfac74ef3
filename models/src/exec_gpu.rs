//! Runs a [`Plan`] on the WGSL kernels (`kernels::gpu::ops`) over one storage buffer.
//!
//! Construction does all device work: one buffer holding the plan's f32 weights (word 0),
//! its int8 weights (packed 4 per word) and its arena; every op lowered to dispatches, each
//! with its pipeline (one per kernel entry point, shared), bind group and params (all in one
//! uniform buffer, at aligned offsets); one staging buffer for the outputs. [`GpuExecutor::run`]
//! then records every dispatch into one encoder, submits once, copies the outputs to the
//! staging buffer and maps it: one readback per run, and no device object created.

use std::num::NonZeroU64;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::Duration;

use kernels::gpu::ops::conv::int8;
use kernels::gpu::ops::{ddim, linear};
use kernels::gpu::{GpuContext, GpuError, ShaderChecks, bytemuck, wgpu};

use crate::exec_cpu::ExecError;
use crate::plan::{InputId, Plan, Storage, TensorId};

mod denoise;
mod lower;
pub use denoise::{DenoiseLoop, DenoiseLoopError};
use lower::{Kernel, Locator, lower};

/// Longest a run may take before it is reported as [`GpuError::Timeout`] instead of hanging.
pub const RUN_TIMEOUT: Duration = Duration::from_secs(120);

struct Dispatch {
    op: usize,
    pipeline: usize,
    bind_group: wgpu::BindGroup,
    groups: [u32; 3],
}

/// An output's words in `mem`, in the staging buffer and in `host`.
struct OutputSlot {
    /// `None`: the denoise loop's sample.
    id: Option<TensorId>,
    mem_word: u64,
    host_start: usize,
    len: usize,
}

/// Word offsets of one int8 weight set in `mem`: the block of
/// [`kernels::gpu::ops::conv::int8::pack_int8_weights`] at `data`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QuantizedOffsets {
    /// `[out_c, k_padded]` i8 packed 4 per word, byte k of a word = element 4w + k.
    pub data: u32,
    /// `[out_c]` f32.
    pub scales: u32,
    /// `[out_c]` i32 (Σ of each row).
    pub row_sums: u32,
}

/// Timestamp queries for [`GpuExecutor::run_timed`]: one begin/end pair per dispatch.
struct Timing {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
}

/// A plan bound to its device buffer.
pub struct GpuExecutor {
    ctx: Arc<GpuContext>,
    plan: Arc<Plan>,
    mem: wgpu::Buffer,
    arena_word: u64,
    quantized: Vec<QuantizedOffsets>,
    pipelines: Vec<wgpu::ComputePipeline>,
    dispatches: Vec<Dispatch>,
    /// Keeps the params alive (bound by every dispatch's bind group).
    _uniforms: wgpu::Buffer,
    staging: wgpu::Buffer,
    outputs: Vec<OutputSlot>,
    host: Vec<f32>,
    map_state: Arc<AtomicU8>,
    timing: Option<Timing>,
    created: usize,
    /// The denoise loop's sample (word, length), if built with one.
    sample: Option<(u64, usize)>,
}

impl std::fmt::Debug for GpuExecutor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuExecutor")
            .field("ctx", &self.ctx)
            .field("dispatches", &self.dispatches.len())
            .field("pipelines", &self.pipelines.len())
            .finish_non_exhaustive()
    }
}

const MAP_PENDING: u8 = 0;
const MAP_OK: u8 = 1;
const MAP_FAILED: u8 = 2;

impl GpuExecutor {
    /// Uploads the plan and prepares every dispatch. Ops the backend does not lower yet are
    /// [`GpuError::Unsupported`]; a plan bigger than one storage binding is `TooLarge`.
    pub fn new(ctx: Arc<GpuContext>, plan: Arc<Plan>) -> Result<Self, GpuError> {
        Self::with_checks(ctx, plan, ShaderChecks::Checked)
    }

    /// [`new`](Self::new) with the shaders' runtime checks chosen (`Checked` is `new`'s).
    pub fn with_checks(
        ctx: Arc<GpuContext>,
        plan: Arc<Plan>,
        checks: ShaderChecks,
    ) -> Result<Self, GpuError> {
        match Self::build(ctx, plan, checks, None) {
            Ok(ex) => Ok(ex),
            Err(DenoiseLoopError::Gpu(e)) => Err(e),
            // Only a loop has other errors; kept typed rather than asserted away.
            Err(other) => Err(GpuError::Unsupported {
                op: other.to_string(),
            }),
        }
    }

    /// A denoise-step plan with its whole DDIM loop on the device: [`run`](Self::run) takes
    /// every step of `denoise.scheduler` in one submit, from the sample written with
    /// [`set_sample`](Self::set_sample) (the plan's other inputs, e.g. the cached K/V, are
    /// set as usual), and [`sample`](Self::sample) is the result.
    pub fn with_denoise_loop(
        ctx: Arc<GpuContext>,
        plan: Arc<Plan>,
        denoise: &DenoiseLoop<'_>,
    ) -> Result<Self, DenoiseLoopError> {
        Self::build(ctx, plan, ShaderChecks::Checked, Some(denoise))
    }

    fn build(
        ctx: Arc<GpuContext>,
        plan: Arc<Plan>,
        checks: ShaderChecks,
        denoise: Option<&DenoiseLoop<'_>>,
    ) -> Result<Self, DenoiseLoopError> {
        let device = &ctx.device;
        let mut created = 0usize;

        // Memory: f32 weights, then each int8 set (data, scales, row sums), then the arena.
        let mut words: Vec<u32> = plan.weights.iter().map(|v| v.to_bits()).collect();
        let mut quantized = Vec::with_capacity(plan.quantized.len());
        for q in &plan.quantized {
            let block = int8::Int8Block::of(q);
            let data = words.len() as u64;
            words.extend(int8::pack_int8_weights(q));
            quantized.push(QuantizedOffsets {
                data: word_u32(data)?,
                scales: word_u32(data + block.scales_at as u64)?,
                row_sums: word_u32(data + block.row_sums_at as u64)?,
            });
        }
        // The loop's region: the timestep frequencies (constant) and the running sample.
        let hooks = denoise.map(|d| d.hooks(&plan)).transpose()?;
        let region = match &hooks {
            None => None,
            Some(h) => {
                let freqs = word_u32(words.len() as u64)?;
                let start = words.len();
                words.resize(start + h.half, 0);
                let mut table = vec![0f32; h.half];
                ddim::timestep_frequencies(&mut table);
                for (w, f) in words[start..].iter_mut().zip(&table) {
                    *w = f.to_bits();
                }
                let sample = word_u32(words.len() as u64)?;
                words.resize(words.len() + h.n, 0);
                Some(denoise::LoopRegion {
                    freqs,
                    sample,
                    n: h.n as u32,
                })
            }
        };
        let arena_word = words.len() as u64;
        let total_words = arena_word + plan.arena_len as u64;
        word_u32(total_words)?;
        let bytes = (total_words * 4).max(4);
        ctx.check_storage_size(bytes)?;

        let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mem = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("plan mem"),
            size: bytes,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        created += 1;
        if !words.is_empty() {
            ctx.queue
                .write_buffer(&mem, 0, bytemuck::cast_slice(&words));
        }
        drop(words);

        let locate = Locator {
            plan: &plan,
            arena_word,
            quantized: &quantized,
            linear: linear::LinearVariant::for_adapter(ctx.is_real_gpu()),
        };
        let mut lowered = Vec::new();
        match (denoise, &hooks, region) {
            (Some(d), Some(h), Some(r)) => d.lower(h, r, &locate, &mut lowered)?,
            _ => {
                for (i, op) in plan.ops.iter().enumerate() {
                    lower(i, op, &locate, &mut lowered)?;
                }
            }
        }

        // Pipelines, one per entry point used.
        let layout = ctx.kernel_bind_group_layout();
        created += 1;
        let mut kernels: Vec<Kernel> = Vec::new();
        let mut pipelines = Vec::new();
        let mut pipeline_of = Vec::with_capacity(lowered.len());
        for l in &lowered {
            let index = match kernels.iter().position(|k| *k == l.kernel) {
                Some(i) => i,
                None => {
                    pipelines.push(ctx.create_pipeline_with(
                        l.kernel.entry,
                        l.kernel.wgsl,
                        l.kernel.entry,
                        &layout,
                        checks,
                    )?);
                    created += 1;
                    kernels.push(l.kernel);
                    kernels.len() - 1
                }
            };
            pipeline_of.push(index);
        }

        // Params: one uniform buffer, each dispatch's at an aligned offset.
        let align = u64::from(ctx.limits.min_uniform_buffer_offset_alignment).max(16);
        let mut uniform_bytes = Vec::new();
        let mut param_at = Vec::with_capacity(lowered.len());
        for l in &lowered {
            let at = (uniform_bytes.len() as u64).next_multiple_of(align);
            uniform_bytes.resize(at as usize, 0);
            uniform_bytes.extend_from_slice(&l.params);
            let padded = (l.params.len() as u64).next_multiple_of(16).max(16);
            uniform_bytes.resize((at + padded) as usize, 0);
            param_at.push((at, padded));
        }
        uniform_bytes.resize(uniform_bytes.len().max(16), 0);
        let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("plan params"),
            size: uniform_bytes.len() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        created += 1;
        ctx.queue.write_buffer(&uniforms, 0, &uniform_bytes);

        let mut dispatches = Vec::with_capacity(lowered.len());
        for ((l, &pipeline), &(at, size)) in lowered.iter().zip(&pipeline_of).zip(&param_at) {
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(l.kernel.entry),
                layout: &layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: mem.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: &uniforms,
                            offset: at,
                            size: NonZeroU64::new(size),
                        }),
                    },
                ],
            });
            created += 1;
            dispatches.push(Dispatch {
                op: l.op,
                pipeline,
                bind_group,
                groups: l.groups,
            });
        }

        // Outputs: one staging buffer, one host vector.
        let mut outputs = Vec::with_capacity(plan.outputs.len());
        let mut host_len = 0usize;
        for &(_, id) in &plan.outputs {
            let len = plan.tensor(id).len();
            outputs.push(OutputSlot {
                id: Some(id),
                mem_word: locate.word(id),
                host_start: host_len,
                len,
            });
            host_len += len;
        }
        if let Some(r) = region {
            outputs.push(OutputSlot {
                id: None,
                mem_word: u64::from(r.sample),
                host_start: host_len,
                len: r.n as usize,
            });
            host_len += r.n as usize;
        }
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("plan outputs"),
            size: (host_len as u64 * 4).max(4),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        created += 1;

        let timing = Self::make_timing(&ctx, dispatches.len(), &mut created);

        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuError::Validation {
                what: "the plan's buffers".into(),
                message: e.to_string(),
            }
            .into());
        }
        if pollster::block_on(oom.pop()).is_some() {
            return Err(GpuError::OutOfMemory.into());
        }
        ctx.check_health()?;
        Ok(Self {
            ctx,
            plan,
            mem,
            arena_word,
            quantized,
            pipelines,
            dispatches,
            _uniforms: uniforms,
            staging,
            outputs,
            host: vec![0.0; host_len],
            map_state: Arc::new(AtomicU8::new(MAP_PENDING)),
            timing,
            created,
            sample: region.map(|r| (u64::from(r.sample), r.n as usize)),
        })
    }

    /// Query set and buffers for per-dispatch timestamps, when the adapter has them and the
    /// plan's begin/end pairs fit one query set.
    fn make_timing(ctx: &GpuContext, dispatches: usize, created: &mut usize) -> Option<Timing> {
        let count = 2 * dispatches as u32;
        if !ctx.features.contains(wgpu::Features::TIMESTAMP_QUERY)
            || count == 0
            || count > wgpu::QUERY_SET_MAX_QUERIES
        {
            return None;
        }
        let queries = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("per-kernel timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let bytes = u64::from(count) * 8;
        let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        *created += 3;
        Some(Timing {
            queries,
            resolve,
            readback,
        })
    }

    /// The plan it runs.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// The plan, shared (moving it to another backend copies no weights).
    pub fn shared_plan(&self) -> Arc<Plan> {
        Arc::clone(&self.plan)
    }

    /// The wgpu device and queue it runs on.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Device objects (buffers, bind groups, layouts, pipelines, query sets) this executor
    /// created; fixed after [`new`](Self::new).
    pub fn device_objects_created(&self) -> usize {
        self.created
    }

    /// Dispatches per run.
    pub fn dispatch_count(&self) -> usize {
        self.dispatches.len()
    }

    /// Where int8 weight set `i` lives in the buffer.
    pub fn quantized_offsets(&self, i: usize) -> Option<QuantizedOffsets> {
        self.quantized.get(i).copied()
    }

    /// Writes `data` into the input `name` (queued; it lands before the next run's kernels).
    /// Found by name on each call: see [`set_input_id`](Self::set_input_id).
    pub fn set_input(&mut self, name: &str, data: &[f32]) -> Result<(), ExecError> {
        let id = self
            .plan
            .find_input(name)
            .ok_or_else(|| ExecError::UnknownInput(name.to_owned()))?;
        self.set_input_id(id, data)
    }

    /// Writes `data` into input `id`, resolved once with [`Plan::find_input`].
    pub fn set_input_id(&mut self, id: InputId, data: &[f32]) -> Result<(), ExecError> {
        let (name, tensor) = self.plan.input_at(id).ok_or(ExecError::NoInput(id))?;
        let desc = self.plan.tensor(tensor);
        let want = desc.len();
        if data.len() != want {
            return Err(ExecError::InputLength {
                name: name.to_owned(),
                got: data.len(),
                want,
            });
        }
        if let Some(index) = data.iter().position(|v| !v.is_finite()) {
            return Err(ExecError::NonFinite {
                name: name.to_owned(),
                index,
            });
        }
        if want > 0 && desc.storage == Storage::Activation {
            let word = self.arena_word + self.plan.offsets[tensor.0 as usize] as u64;
            self.ctx
                .queue
                .write_buffer(&self.mem, word * 4, bytemuck::cast_slice(data));
        }
        Ok(())
    }

    /// Writes the denoise loop's starting sample (the initial noise). `InputLength` (named
    /// `sample`) also when the executor has no loop.
    pub fn set_sample(&mut self, data: &[f32]) -> Result<(), ExecError> {
        let (word, want) = self.sample.unwrap_or((0, 0));
        if data.len() != want || self.sample.is_none() {
            return Err(ExecError::InputLength {
                name: "sample".into(),
                got: data.len(),
                want,
            });
        }
        if let Some(index) = data.iter().position(|v| !v.is_finite()) {
            return Err(ExecError::NonFinite {
                name: "sample".into(),
                index,
            });
        }
        self.ctx
            .queue
            .write_buffer(&self.mem, word * 4, bytemuck::cast_slice(data));
        Ok(())
    }

    /// The denoise loop's sample after the last run (every step taken).
    pub fn sample(&self) -> Option<&[f32]> {
        let slot = self.outputs.iter().find(|o| o.id.is_none())?;
        Some(&self.host[slot.host_start..slot.host_start + slot.len])
    }

    /// An output of the last run.
    pub fn output(&self, name: &str) -> Option<&[f32]> {
        let id = self.plan.output(name)?;
        self.output_id(id)
    }

    /// An output of the last run, by tensor.
    pub fn output_id(&self, id: TensorId) -> Option<&[f32]> {
        let slot = self.outputs.iter().find(|o| o.id == Some(id))?;
        Some(&self.host[slot.host_start..slot.host_start + slot.len])
    }

    /// Runs every op in order: one encoder, one compute pass, one submit, one readback.
    pub fn run(&mut self) -> Result<(), GpuError> {
        self.ctx.check_health()?;
        let mut encoder = self
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("run") });
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("plan"),
                timestamp_writes: None,
            });
            for d in &self.dispatches {
                pass.set_pipeline(&self.pipelines[d.pipeline]);
                pass.set_bind_group(0, &d.bind_group, &[]);
                let [x, y, z] = d.groups;
                pass.dispatch_workgroups(x, y, z);
            }
        }
        self.copy_outputs(&mut encoder);
        self.ctx.queue.submit([encoder.finish()]);
        self.read_outputs()
    }

    /// [`run`](Self::run) with one compute pass per dispatch, each timed by timestamp queries:
    /// returns (op index, GPU nanoseconds) per op that dispatched anything, in plan order.
    /// [`GpuError::NoTimestamps`] when the adapter has no timestamp queries.
    pub fn run_timed(&mut self) -> Result<Vec<(usize, u64)>, GpuError> {
        let Some(timing) = &self.timing else {
            return Err(GpuError::NoTimestamps);
        };
        self.ctx.check_health()?;
        let mut encoder = self
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("run_timed"),
            });
        for (i, d) in self.dispatches.iter().enumerate() {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("op"),
                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                    query_set: &timing.queries,
                    beginning_of_pass_write_index: Some(2 * i as u32),
                    end_of_pass_write_index: Some(2 * i as u32 + 1),
                }),
            });
            pass.set_pipeline(&self.pipelines[d.pipeline]);
            pass.set_bind_group(0, &d.bind_group, &[]);
            let [x, y, z] = d.groups;
            pass.dispatch_workgroups(x, y, z);
        }
        let count = 2 * self.dispatches.len() as u32;
        encoder.resolve_query_set(&timing.queries, 0..count, &timing.resolve, 0);
        encoder.copy_buffer_to_buffer(
            &timing.resolve,
            0,
            &timing.readback,
            0,
            u64::from(count) * 8,
        );
        self.copy_outputs(&mut encoder);
        self.ctx.queue.submit([encoder.finish()]);
        self.read_outputs()?;

        let mut ticks = vec![0u64; count as usize];
        let timing = self.timing.as_ref().expect("checked above");
        map_and_copy(&self.ctx, &timing.readback, &self.map_state, &mut ticks)?;
        let period = f64::from(self.ctx.queue.get_timestamp_period());
        let mut per_op: Vec<(usize, u64)> = Vec::new();
        for (d, pair) in self.dispatches.iter().zip(ticks.chunks_exact(2)) {
            let ns = (pair[1].saturating_sub(pair[0]) as f64 * period) as u64;
            match per_op.last_mut() {
                Some((op, total)) if *op == d.op => *total += ns,
                _ => per_op.push((d.op, ns)),
            }
        }
        Ok(per_op)
    }

    fn copy_outputs(&self, encoder: &mut wgpu::CommandEncoder) {
        for o in &self.outputs {
            if o.len > 0 {
                encoder.copy_buffer_to_buffer(
                    &self.mem,
                    o.mem_word * 4,
                    &self.staging,
                    o.host_start as u64 * 4,
                    o.len as u64 * 4,
                );
            }
        }
    }

    fn read_outputs(&mut self) -> Result<(), GpuError> {
        if self.host.is_empty() {
            return wait(&self.ctx);
        }
        map_and_copy(&self.ctx, &self.staging, &self.map_state, &mut self.host)
    }
}

/// Maps `buffer` (after the last submit), copies its first `out.len()` values into `out`
/// and unmaps it. The callback only flips a shared flag: nothing allocated by us per call.
fn map_and_copy<T: bytemuck::Pod>(
    ctx: &GpuContext,
    buffer: &wgpu::Buffer,
    state: &Arc<AtomicU8>,
    out: &mut [T],
) -> Result<(), GpuError> {
    let bytes = std::mem::size_of_val(out) as u64;
    let slice = buffer.slice(..bytes);
    state.store(MAP_PENDING, Ordering::Release);
    let flag = Arc::clone(state);
    slice.map_async(wgpu::MapMode::Read, move |r| {
        flag.store(
            if r.is_ok() { MAP_OK } else { MAP_FAILED },
            Ordering::Release,
        );
    });
    wait(ctx)?;
    match state.load(Ordering::Acquire) {
        MAP_OK => {}
        MAP_FAILED => return Err(GpuError::Map("map_async reported failure".into())),
        _ => return Err(GpuError::Map("the map did not complete".into())),
    }
    {
        let view = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Map(e.to_string()))?;
        out.copy_from_slice(bytemuck::cast_slice(&view));
    }
    buffer.unmap();
    Ok(())
}

/// Waits for the last submit (at most [`RUN_TIMEOUT`]), then reports recorded errors.
fn wait(ctx: &GpuContext) -> Result<(), GpuError> {
    ctx.device
        .poll(wgpu::PollType::Wait {
            submission_index: None,
            timeout: Some(RUN_TIMEOUT),
        })
        .map_err(|e| match e {
            wgpu::PollError::Timeout => GpuError::Timeout {
                seconds: RUN_TIMEOUT.as_secs(),
            },
            other => GpuError::DeviceLost(other.to_string()),
        })?;
    ctx.check_health()
}

fn word_u32(word: u64) -> Result<u32, GpuError> {
    u32::try_from(word).map_err(|_| GpuError::TooLarge {
        bytes: word * 4,
        limit: u64::from(u32::MAX) * 4,
    })
}
