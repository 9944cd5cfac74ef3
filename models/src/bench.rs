//! Per-module latency of a model on the CPU kernels or the WGSL backend (`GpuExecutor`), as
//! `midmoe bench` reports it: each expert (int8 as the policy runs it, and f32), the
//! observation plan, one denoise step, the whole DDIM loop and a whole policy inference, timed
//! after warm-up; optionally the GPU time of each op kind from timestamp queries; and the
//! figures as a JSON document.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use kernels::gpu::{Choice, GpuContext, GpuError};

use crate::config::ModelConfig;
use crate::ddim::{DdimError, DdimLoop, DdimScheduler, LoopError, StepOptions};
use crate::exec_cpu::{CpuExecutor, ExecError};
use crate::exec_gpu::{DenoiseLoop, DenoiseLoopError, GpuExecutor};
use crate::frame::Frame;
use crate::modules::{ModulePlanError, expert_image, module_plan};
use crate::plan::{Op, Plan};
use crate::policy::plans::io;
use crate::policy::{Int8Ranges, Policy, PolicyError};
use crate::quant::{self, QuantError};
use crate::transformer::timestep_sinusoid;
use crate::tuning::KernelTuning;
use crate::weights::{WeightSet, deterministic_tensor, deterministic_u8};

/// Warm-up runs before the timed ones.
pub const WARM_UP_RUNS: usize = 2;

/// Why one module could not be timed on a backend.
#[derive(Debug, thiserror::Error)]
pub enum ModuleError {
    /// The device refused a plan or a run.
    #[error(transparent)]
    Gpu(#[from] GpuError),
    /// The device's DDIM loop could not be built.
    #[error(transparent)]
    Loop(#[from] DenoiseLoopError),
    /// An input did not fit the plan.
    #[error(transparent)]
    Input(#[from] ExecError),
    /// The CPU's DDIM loop failed.
    #[error(transparent)]
    Ddim(#[from] LoopError<ExecError>),
    /// The whole policy failed.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// Why the bench could not run at all.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A module's plan could not be built.
    #[error("module plan")]
    Plan(#[source] ModulePlanError),
    /// An int8 expert could not be calibrated on its frame.
    #[error("calibrating {module}")]
    Calibrate {
        /// The module.
        module: String,
        /// Why.
        #[source]
        source: ExecError,
    },
    /// An int8 expert could not be quantised.
    #[error("quantising {module}")]
    Quantize {
        /// The module.
        module: String,
        /// Why.
        #[source]
        source: QuantError,
    },
    /// The model's DDIM schedule is unusable.
    #[error("DDIM scheduler")]
    Scheduler(#[source] DdimError),
    /// The policy could not be built, or failed on the CPU.
    #[error("policy")]
    Policy(#[source] PolicyError),
    /// A module failed on the CPU (there is no backend left to fall back to).
    #[error("{module} on the CPU")]
    Cpu {
        /// The module.
        module: String,
        /// Why.
        #[source]
        source: ModuleError,
    },
}

/// How to bench.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BenchOptions {
    /// Timed runs per module, after [`WARM_UP_RUNS`] (at least 1).
    pub runs: usize,
    /// On wgpu: also the GPU time of each op kind ([`ModuleRow::per_kernel`]).
    pub per_kernel: bool,
    /// On wgpu: time a module that fails there on the CPU instead (the backend was chosen
    /// automatically) rather than report it failed.
    pub cpu_fallback: bool,
    /// The kernels' CPU threads, reported in the document.
    pub threads: usize,
}

/// Latency quantiles in ms.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Quantiles {
    /// Median (nearest rank).
    pub p50_ms: f64,
    /// 99th percentile (nearest rank).
    pub p99_ms: f64,
    /// Largest.
    pub max_ms: f64,
}

impl Quantiles {
    /// Nearest-rank quantiles of samples in ns (the rule of `runtime::latency`); all zero
    /// when there are none.
    pub fn of_ns(samples: &[u64]) -> Self {
        let mut sorted = samples.to_vec();
        sorted.sort_unstable();
        let rank = |q: f64| -> f64 {
            let n = sorted.len();
            if n == 0 {
                return 0.0;
            }
            let i = ((q * n as f64).ceil() as usize).clamp(1, n) - 1;
            sorted[i] as f64 * 1e-6
        };
        Self {
            p50_ms: rank(0.50),
            p99_ms: rank(0.99),
            max_ms: rank(1.0),
        }
    }
}

/// Op kind → median GPU ms per run; `Err` when the adapter cannot time kernels.
pub type KernelTimes = Result<BTreeMap<&'static str, f64>, GpuError>;

/// One timed module.
#[derive(Debug)]
pub struct ModuleRow {
    /// `expert{j}_int8`, `expert{j}_f32`, `observation`, `denoise_step`, `ddim_loop`,
    /// `policy_inference`.
    pub name: String,
    /// Where it ran: `cpu` or `wgpu`.
    pub backend: &'static str,
    /// `Err`: it failed on wgpu (without CPU fallback); the other modules still ran.
    pub stats: Result<Quantiles, ModuleError>,
    /// With [`BenchOptions::per_kernel`], on wgpu: the GPU time per op kind.
    pub per_kernel: Option<KernelTimes>,
}

/// What a bench measured.
#[derive(Debug)]
pub struct BenchReport {
    /// The model config's name.
    pub model: String,
    /// The backend chosen: `cpu` or `wgpu`.
    pub backend: &'static str,
    /// The wgpu adapter's name.
    pub adapter: Option<String>,
    /// The backend choice's one-line report (why the CPU, or which adapter).
    pub choice: String,
    /// The options it ran with.
    pub options: BenchOptions,
    /// Every module, in bench order.
    pub rows: Vec<ModuleRow>,
}

impl BenchReport {
    /// The JSON document of `midmoe bench --json`: `modules` (per module `p50_ms`, `p99_ms`,
    /// `max_ms`, `backend`, or `error`), `backend`, `adapter`, `choice`, `threads`, `model`,
    /// and with per-kernel timing `per_kernel` (per module op kind → ms, or `error`).
    pub fn json(&self) -> serde_json::Value {
        let mut modules = serde_json::Map::new();
        let mut kernels = serde_json::Map::new();
        for r in &self.rows {
            let figures = match &r.stats {
                Ok(q) => {
                    serde_json::json!({"p50_ms": q.p50_ms, "p99_ms": q.p99_ms, "max_ms": q.max_ms, "backend": r.backend})
                }
                Err(e) => serde_json::json!({"error": e.to_string(), "backend": r.backend}),
            };
            modules.insert(r.name.clone(), figures);
            match &r.per_kernel {
                Some(Ok(k)) => {
                    kernels.insert(r.name.clone(), serde_json::json!(k));
                }
                Some(Err(e)) => {
                    kernels.insert(r.name.clone(), serde_json::json!({"error": e.to_string()}));
                }
                None => {}
            }
        }
        let mut doc = serde_json::json!({
            "modules": modules,
            "backend": self.backend,
            "adapter": self.adapter,
            "choice": self.choice,
            "threads": self.options.threads,
            "model": self.model,
        });
        if self.options.per_kernel {
            doc["per_kernel"] = serde_json::Value::Object(kernels);
        }
        doc
    }

    /// `name: why` of every module that failed.
    pub fn failures(&self) -> Vec<String> {
        self.rows
            .iter()
            .filter_map(|r| r.stats.as_ref().err().map(|e| format!("{}: {e}", r.name)))
            .collect()
    }
}

/// [`WARM_UP_RUNS`] calls, then `runs` timed ones.
fn time<E>(runs: usize, mut f: impl FnMut() -> Result<(), E>) -> Result<Quantiles, E> {
    for _ in 0..WARM_UP_RUNS {
        f()?;
    }
    let mut samples = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        f()?;
        samples.push(t.elapsed().as_nanos() as u64);
    }
    Ok(Quantiles::of_ns(&samples))
}

/// The op kind a timed op index names; `plan.ops.len()` is the device loop's own kernels.
pub fn op_kind(plan: &Plan, index: usize) -> &'static str {
    match plan.ops.get(index) {
        None => "DdimLoop",
        Some(op) => match op {
            Op::Conv2d { .. } => "Conv2d",
            Op::Conv2dInt8 { .. } => "Conv2dInt8",
            Op::MaxPool2d { .. } => "MaxPool2d",
            Op::GlobalAvgPool { .. } => "GlobalAvgPool",
            Op::Linear { .. } => "Linear",
            Op::LayerNorm { .. } => "LayerNorm",
            Op::Attention { .. } => "Attention",
            Op::Add { .. } => "Add",
            Op::AddRow { .. } => "AddRow",
            Op::Concat { .. } => "Concat",
            Op::Slice { .. } => "Slice",
            Op::Transpose { .. } => "Transpose",
        },
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

/// Per op kind, the median over a few `run_timed` calls of its summed GPU time (ms).
fn per_kernel(ex: &mut GpuExecutor, runs: usize) -> Result<KernelTimes, ModuleError> {
    let mut samples: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    for _ in 0..runs.clamp(1, 5) {
        let per_op = match ex.run_timed() {
            Ok(p) => p,
            Err(GpuError::NoTimestamps) => return Ok(Err(GpuError::NoTimestamps)),
            Err(e) => return Err(e.into()),
        };
        let mut sums: BTreeMap<&'static str, f64> = BTreeMap::new();
        for (op, ns) in per_op {
            *sums.entry(op_kind(ex.plan(), op)).or_default() += ns as f64 * 1e-6;
        }
        for (kind, ms) in sums {
            samples.entry(kind).or_default().push(ms);
        }
    }
    Ok(Ok(samples
        .into_iter()
        .map(|(k, v)| (k, median(v)))
        .collect()))
}

/// One timed thing: a plan with its inputs, or (`ddim`) the whole DDIM loop of a
/// denoise-step plan.
struct Module {
    name: String,
    plan: Arc<Plan>,
    inputs: Vec<(String, Vec<f32>)>,
    ddim: bool,
}

/// What both backends need for a DDIM loop: the scheduler (timesteps set) and the noise.
struct Ddim {
    scheduler: DdimScheduler,
    noise: Vec<f32>,
}

fn time_cpu(
    m: &Module,
    ddim: &Ddim,
    runs: usize,
    tuning: &KernelTuning,
) -> Result<Quantiles, ModuleError> {
    let mut ex = CpuExecutor::tuned(Arc::clone(&m.plan), tuning);
    for (name, v) in &m.inputs {
        ex.set_input(name, v)?;
    }
    if !m.ddim {
        return time(runs, || {
            ex.run();
            Ok::<_, ModuleError>(())
        });
    }
    let d = m
        .plan
        .input(io::SINUSOID)
        .map_or(0, |id| m.plan.tensor(id).len());
    let (mut sample, mut sinusoid) = (ddim.noise.clone(), vec![0f32; d]);
    let mut lp = DdimLoop::new(sample.len());
    time(runs, || {
        sample.copy_from_slice(&ddim.noise);
        lp.run(
            &ddim.scheduler,
            &mut sample,
            StepOptions::default(),
            None,
            |x, t, eps| {
                ex.set_input(io::NOISY, x)?;
                timestep_sinusoid(t as f32, &mut sinusoid);
                ex.set_input(io::SINUSOID, &sinusoid)?;
                ex.run();
                eps.copy_from_slice(ex.output(io::MODEL_OUTPUT).unwrap_or(&[]));
                Ok::<_, ExecError>(())
            },
        )
        .map_err(ModuleError::from)
    })
}

fn time_gpu(
    ctx: &Arc<GpuContext>,
    m: &Module,
    ddim: &Ddim,
    runs: usize,
    kernels: bool,
) -> Result<(Quantiles, Option<KernelTimes>), ModuleError> {
    let mut ex = if m.ddim {
        GpuExecutor::with_denoise_loop(
            Arc::clone(ctx),
            Arc::clone(&m.plan),
            &DenoiseLoop {
                scheduler: &ddim.scheduler,
                options: StepOptions::default(),
                noisy: io::NOISY,
                sinusoid: io::SINUSOID,
                model_output: io::MODEL_OUTPUT,
            },
        )?
    } else {
        GpuExecutor::new(Arc::clone(ctx), Arc::clone(&m.plan))?
    };
    for (name, v) in &m.inputs {
        ex.set_input(name, v)?;
    }
    let stats = time(runs, || {
        if m.ddim {
            ex.set_sample(&ddim.noise)?;
        }
        ex.run().map_err(ModuleError::from)
    })?;
    let kernels = if kernels {
        Some(per_kernel(&mut ex, runs)?)
    } else {
        None
    };
    Ok((stats, kernels))
}

/// The benched modules: experts (int8 as the policy runs them, calibrated on one frame, and
/// f32), the observation plan, one denoise step, and the whole DDIM loop.
fn modules(
    cfg: &ModelConfig,
    ws: &WeightSet,
    frames: &[Frame<'_>],
    tuning: &KernelTuning,
) -> Result<Vec<Module>, BenchError> {
    let plan_of = |name: &str| module_plan(cfg, ws, name).map_err(BenchError::Plan);
    let deterministic = |plan: &Plan| -> Vec<(String, Vec<f32>)> {
        plan.inputs
            .iter()
            .map(|(n, id)| (n.clone(), deterministic_tensor(n, &plan.tensor(*id).shape)))
            .collect()
    };
    let mut out = Vec::new();
    for (j, e) in cfg.experts.iter().enumerate() {
        let plan = plan_of(&format!("expert{j}"))?;
        let inputs = vec![("image".to_owned(), expert_image(cfg, e, frames))];
        if e.int8 {
            let module = format!("expert{j}_int8");
            let cal = quant::calibrate(&plan, std::slice::from_ref(&inputs)).map_err(|source| {
                BenchError::Calibrate {
                    module: module.clone(),
                    source,
                }
            })?;
            let q = quant::quantize_tuned(&plan, &cal, |_| true, tuning).map_err(|source| {
                BenchError::Quantize {
                    module: module.clone(),
                    source,
                }
            })?;
            out.push(Module {
                name: module,
                plan: Arc::new(q),
                inputs: inputs.clone(),
                ddim: false,
            });
        }
        out.push(Module {
            name: format!("expert{j}_f32"),
            plan,
            inputs,
            ddim: false,
        });
    }
    for name in ["observation", "denoise_step"] {
        let plan = plan_of(name)?;
        out.push(Module {
            name: name.to_owned(),
            inputs: deterministic(&plan),
            plan,
            ddim: false,
        });
    }
    let step = plan_of("denoise_step")?;
    out.push(Module {
        name: "ddim_loop".to_owned(),
        inputs: deterministic(&step)
            .into_iter()
            .filter(|(n, _)| n != io::NOISY && n != io::SINUSOID)
            .collect(),
        plan: step,
        ddim: true,
    });
    Ok(out)
}

/// Times every module of the model (deterministic 480×640 camera frames and noise) on the
/// chosen backend, then a whole policy inference as the run time does it (trunks, experts,
/// encoder, the DDIM loop — one submit on wgpu — built on the CPU and moved to the device).
/// On wgpu, a module that fails is timed on the CPU when [`BenchOptions::cpu_fallback`]
/// says so (`on_fallback` is told the module and why first), and reported failed otherwise.
/// The CPU's convolutions take their forms from `tuning`.
pub fn bench(
    cfg: &ModelConfig,
    ws: &WeightSet,
    choice: &Choice,
    options: BenchOptions,
    tuning: &KernelTuning,
    mut on_fallback: impl FnMut(&str, &ModuleError),
) -> Result<BenchReport, BenchError> {
    let runs = options.runs.max(1);
    let frames_data: Vec<Vec<u8>> = (0..cfg.cameras.count)
        .map(|i| deterministic_u8(&format!("bench.camera.{i}"), 480 * 640 * 3))
        .collect();
    let frames: Vec<Frame<'_>> = frames_data
        .iter()
        .map(|d| Frame {
            data: d,
            height: 480,
            width: 640,
        })
        .collect();
    let mut scheduler =
        DdimScheduler::new(cfg.diffusion.scheduler.clone()).map_err(BenchError::Scheduler)?;
    scheduler
        .set_timesteps(cfg.diffusion.inference_steps)
        .map_err(BenchError::Scheduler)?;
    let ddim = Ddim {
        scheduler,
        noise: deterministic_tensor("bench.noise", &[cfg.action.chunk, cfg.action.dim]),
    };
    let ctx = match choice {
        Choice::Wgpu(ctx) => Some(Arc::clone(ctx)),
        Choice::Cpu(_) => None,
    };
    let on_cpu = |m: &Module| -> Result<ModuleRow, BenchError> {
        Ok(ModuleRow {
            stats: Ok(
                time_cpu(m, &ddim, runs, tuning).map_err(|source| BenchError::Cpu {
                    module: m.name.clone(),
                    source,
                })?,
            ),
            name: m.name.clone(),
            backend: "cpu",
            per_kernel: None,
        })
    };

    let mut rows = Vec::new();
    for m in modules(cfg, ws, &frames, tuning)? {
        let row = match &ctx {
            None => on_cpu(&m)?,
            Some(ctx) => match time_gpu(ctx, &m, &ddim, runs, options.per_kernel) {
                Ok((stats, per_kernel)) => ModuleRow {
                    name: m.name.clone(),
                    backend: "wgpu",
                    stats: Ok(stats),
                    per_kernel,
                },
                Err(e) if options.cpu_fallback => {
                    on_fallback(&m.name, &e);
                    on_cpu(&m)?
                }
                // Reported, and the other modules still timed.
                Err(e) => ModuleRow {
                    name: m.name.clone(),
                    backend: "wgpu",
                    stats: Err(e),
                    per_kernel: None,
                },
            },
        };
        rows.push(row);
    }
    let qpos = vec![0.0f32; cfg.action.dim];
    let mut actions = vec![0f32; cfg.action.chunk * cfg.action.dim];
    let calibration = std::slice::from_ref(&frames);
    let cpu_policy = || {
        Policy::build(cfg, ws, Int8Ranges::Frames(calibration), 0, tuning)
            .map_err(BenchError::Policy)
    };
    let placed = match &ctx {
        None => Ok((cpu_policy()?, "cpu")),
        Some(ctx) => match cpu_policy()?.to_gpu(ctx) {
            Ok(p) => Ok((p, "wgpu")),
            Err(e) if options.cpu_fallback => {
                on_fallback("policy_inference", &ModuleError::from(e));
                Ok((cpu_policy()?, "cpu"))
            }
            Err(e) => Err(ModuleError::from(e)),
        },
    };
    rows.push(match placed {
        Ok((mut policy, backend)) => ModuleRow {
            name: "policy_inference".to_owned(),
            backend,
            stats: Ok(time(runs, || policy.infer(&frames, &qpos, &mut actions))
                .map_err(BenchError::Policy)?),
            per_kernel: None,
        },
        Err(e) => ModuleRow {
            name: "policy_inference".to_owned(),
            backend: "wgpu",
            stats: Err(e),
            per_kernel: None,
        },
    });
    let (backend, adapter) = match choice {
        Choice::Wgpu(ctx) => ("wgpu", Some(ctx.info.name.clone())),
        Choice::Cpu(_) => ("cpu", None),
    };
    Ok(BenchReport {
        model: cfg.name.clone(),
        backend,
        adapter,
        choice: choice.to_string(),
        options: BenchOptions { runs, ..options },
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::policy_spec;
    use kernels::gpu::CpuReason;

    /// Every op of the tiny model's plans is named by its own variant (the name the
    /// per-kernel table shows), and the index past the plan is the device loop's kernels.
    #[test]
    fn op_kinds_name_each_ops_variant() {
        let cfg = ModelConfig::load("tiny").unwrap();
        let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
        for module in ["expert0", "observation", "denoise_step"] {
            let plan = module_plan(&cfg, &ws, module).unwrap();
            for (i, op) in plan.ops.iter().enumerate() {
                let debug = format!("{op:?}");
                let kind = op_kind(&plan, i);
                assert!(
                    debug.starts_with(&format!("{kind} ")) || debug == kind,
                    "{module} op {i}: {kind} for {debug}"
                );
            }
            assert_eq!(op_kind(&plan, plan.ops.len()), "DdimLoop");
        }
    }

    #[test]
    fn median_is_the_middle_value_and_zero_when_empty() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![]), 0.0);
    }

    #[test]
    fn quantiles_are_nearest_rank_in_ms() {
        let ns: Vec<u64> = (1..=1000).rev().map(|v| v * 1_000_000).collect();
        let q = Quantiles::of_ns(&ns);
        assert_eq!((q.p50_ms, q.p99_ms, q.max_ms), (500.0, 990.0, 1000.0));
        assert_eq!(Quantiles::of_ns(&[]), Quantiles::default());
    }

    /// On the CPU every module is timed and the document holds each one's figures.
    #[test]
    fn the_tiny_model_on_the_cpu() {
        let cfg = ModelConfig::load("tiny").unwrap();
        let ws = WeightSet::deterministic(&policy_spec(&cfg).unwrap());
        let options = BenchOptions {
            runs: 1,
            per_kernel: false,
            cpu_fallback: false,
            threads: 1,
        };
        let choice = Choice::Cpu(CpuReason::Requested);
        let tuning = KernelTuning::fixed();
        let report = bench(&cfg, &ws, &choice, options, &tuning, |m, e| {
            panic!("no fallback on the CPU: {m}: {e}")
        })
        .unwrap();
        let names: Vec<&str> = report.rows.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "expert0_f32",
                "expert1_f32",
                "observation",
                "denoise_step",
                "ddim_loop",
                "policy_inference"
            ]
        );
        assert!(report.failures().is_empty());
        let doc = report.json();
        assert_eq!(doc["backend"], "cpu");
        assert_eq!(doc["model"], "tiny");
        assert!(doc.get("per_kernel").is_none());
        for name in names {
            let m = &doc["modules"][name];
            assert_eq!(m["backend"], "cpu", "{doc}");
            assert!(m["p50_ms"].as_f64().is_some_and(|v| v > 0.0), "{doc}");
        }
    }
}
