//! `midmoe bench`: per-module latency on the CPU kernels or the WGSL backend (`GpuExecutor`),
//! and with `--per-kernel` the GPU time of each op kind from timestamp queries; with
//! `--system`, the whole run time per component (`bench_system`).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use clap::Args;
use kernels::cpu::image::{ResizeShape, resize_normalize};
use kernels::gpu::{Choice, GpuContext, GpuError};
use models::config::ModelConfig;
use models::ddim::{DdimLoop, DdimScheduler, LoopError, StepOptions};
use models::exec_cpu::{CpuExecutor, ExecError};
use models::exec_gpu::{DenoiseLoop, DenoiseLoopError, GpuExecutor};
use models::plan::{Op, Plan};
use models::policy::plans::io;
use models::policy::{Frame, Policy};
use models::quant;
use models::transformer::timestep_sinusoid;
use models::weights::{WeightSet, deterministic_tensor, deterministic_u8};
use runtime::latency::LatencyRecorder;

use super::bench_system::{DEFAULT_DURATION_S, SystemBench, bench_system, check_output};
use super::latency_chart::{Component, write_json_atomically, write_latency_chart};
use super::{Backend, ModelArgs, build_err, module_plan};
use crate::cli::CliError;

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[arg(long, value_enum, default_value_t = Backend::Auto)]
    backend: Backend,
    /// Timed runs per module (after 2 warm-up runs).
    #[arg(long, default_value_t = 20, conflicts_with = "system")]
    runs: usize,
    /// Also write the figures as JSON.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Also draw the figures as a PNG bar chart (p50 / p99 / max per module, log-scale ms).
    #[arg(long, value_name = "FILE")]
    png: Option<PathBuf>,
    /// On wgpu: the GPU time of each op kind per module (timestamp queries).
    #[arg(long, conflicts_with = "system")]
    per_kernel: bool,
    /// The whole run time instead of single modules: synthetic cameras, the experts, the
    /// policy, the control loop and simulated buses, reported per component from the run's
    /// telemetry.
    #[arg(long)]
    system: bool,
    /// With --system: seconds to run [default: 10].
    #[arg(
        long,
        requires = "system",
        value_name = "S",
        allow_negative_numbers = true
    )]
    duration: Option<f64>,
}

/// Why one module could not be timed on a backend.
#[derive(Debug, thiserror::Error)]
enum ModuleError {
    #[error(transparent)]
    Gpu(#[from] GpuError),
    #[error(transparent)]
    Loop(#[from] DenoiseLoopError),
    #[error(transparent)]
    Input(#[from] ExecError),
    #[error(transparent)]
    Ddim(#[from] LoopError<ExecError>),
    #[error(transparent)]
    Policy(#[from] models::policy::PolicyError),
}

/// One timed thing: a plan with its inputs, or (`ddim`) the whole DDIM loop of a
/// denoise-step plan.
struct Module {
    name: String,
    plan: Arc<Plan>,
    inputs: Vec<(String, Vec<f32>)>,
    ddim: bool,
}

/// p50, p99, max in ms.
type Stats = [f64; 3];

/// Op kind → median GPU ms per run; `Err` when the adapter cannot time kernels.
type KernelTimes = Result<BTreeMap<&'static str, f64>, GpuError>;

struct Row {
    name: String,
    backend: &'static str,
    /// `Err`: it failed on wgpu (`--backend wgpu`); the other modules still run.
    stats: Result<Stats, ModuleError>,
    per_kernel: Option<KernelTimes>,
}

/// Two warm-up calls, then `runs` timed ones.
fn time<E>(runs: usize, mut f: impl FnMut() -> Result<(), E>) -> Result<Stats, E> {
    f()?;
    f()?;
    let mut rec = LatencyRecorder::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        f()?;
        rec.record(t.elapsed().as_nanos() as u64);
    }
    let s = rec.summary(1e-6);
    Ok([s.p50, s.p99, s.max])
}

/// The op kind a timed op index names; `plan.ops.len()` is the device loop's own kernels.
fn op_kind(plan: &Plan, index: usize) -> &'static str {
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

/// What both backends need for a DDIM loop: the scheduler (timesteps set) and the noise.
struct Ddim {
    scheduler: DdimScheduler,
    noise: Vec<f32>,
}

fn time_cpu(m: &Module, ddim: &Ddim, runs: usize) -> Result<Stats, ModuleError> {
    let mut ex = CpuExecutor::new(Arc::clone(&m.plan));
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
) -> Result<(Stats, Option<KernelTimes>), ModuleError> {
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
) -> Result<Vec<Module>, CliError> {
    let deterministic = |plan: &Plan| -> Vec<(String, Vec<f32>)> {
        plan.inputs
            .iter()
            .map(|(n, id)| (n.clone(), deterministic_tensor(n, &plan.tensor(*id).shape)))
            .collect()
    };
    let mut out = Vec::new();
    for (j, e) in cfg.experts.iter().enumerate() {
        let plan = module_plan(cfg, ws, &format!("expert{j}"))?;
        let mut image = vec![0f32; 3 * e.height * e.width];
        let frame = &frames[e.camera];
        let shape = ResizeShape {
            src_h: frame.height,
            src_w: frame.width,
            dst_h: e.height,
            dst_w: e.width,
        };
        resize_normalize(
            &shape,
            frame.data,
            cfg.cameras.mean,
            cfg.cameras.std,
            &mut image,
        );
        let inputs = vec![("image".to_owned(), image)];
        if e.int8 {
            let cal = quant::calibrate(&plan, std::slice::from_ref(&inputs)).map_err(build_err)?;
            let q = Arc::new(quant::quantize(&plan, &cal, |_| true).map_err(build_err)?);
            out.push(Module {
                name: format!("expert{j}_int8"),
                plan: q,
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
        let plan = module_plan(cfg, ws, name)?;
        out.push(Module {
            name: name.to_owned(),
            inputs: deterministic(&plan),
            plan,
            ddim: false,
        });
    }
    let step = module_plan(cfg, ws, "denoise_step")?;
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

/// The kernels' threads: the caller and one helper unless `MIDMOE_THREADS=1`.
fn threads() -> usize {
    if std::env::var_os("MIDMOE_THREADS").is_some_and(|v| v == "1") {
        1
    } else {
        2
    }
}

/// Per-module latency (p50, p99, max) over repeated runs after warm-up; with `--system`,
/// per component of a whole run.
pub fn bench(args: BenchArgs) -> Result<(), CliError> {
    if args.system {
        return bench_system(&SystemBench {
            model: &args.model.model,
            weights: args.model.weights.as_deref(),
            backend: args.backend,
            duration_s: args.duration.unwrap_or(DEFAULT_DURATION_S),
            json: args.json.as_deref(),
            png: args.png.as_deref(),
            threads: threads(),
        });
    }
    if let Some(p) = &args.json {
        check_output("--json", p)?;
    }
    if let Some(p) = &args.png {
        check_output("--png", p)?;
    }
    let choice = args.backend.choose()?;
    println!("backend: {choice}");
    let (cfg, ws) = args.model.load()?;
    let runs = args.runs.max(1);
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
    let mut scheduler = DdimScheduler::new(cfg.diffusion.scheduler.clone()).map_err(build_err)?;
    scheduler
        .set_timesteps(cfg.diffusion.inference_steps)
        .map_err(build_err)?;
    let ddim = Ddim {
        scheduler,
        noise: deterministic_tensor("bench.noise", &[cfg.action.chunk, cfg.action.dim]),
    };
    let ctx = match &choice {
        Choice::Wgpu(ctx) => Some(Arc::clone(ctx)),
        Choice::Cpu(_) => None,
    };
    let module_err = |name: &str, e: ModuleError| CliError::Argument(format!("{name}: {e}"));

    let mut rows = Vec::new();
    for m in modules(&cfg, &ws, &frames)? {
        let on_cpu = |m: &Module| -> Result<Row, CliError> {
            Ok(Row {
                stats: Ok(time_cpu(m, &ddim, runs).map_err(|e| module_err(&m.name, e))?),
                name: m.name.clone(),
                backend: "cpu",
                per_kernel: None,
            })
        };
        let row = match &ctx {
            None => on_cpu(&m)?,
            Some(ctx) => match time_gpu(ctx, &m, &ddim, runs, args.per_kernel) {
                Ok((stats, per_kernel)) => Row {
                    name: m.name.clone(),
                    backend: "wgpu",
                    stats: Ok(stats),
                    per_kernel,
                },
                // Auto promised a working backend: this module goes back to the CPU.
                Err(e) if args.backend == Backend::Auto => {
                    eprintln!("{}: on wgpu: {e}; timing it on the CPU instead", m.name);
                    on_cpu(&m)?
                }
                // Asked for wgpu: reported, and the other modules still timed.
                Err(e) => Row {
                    name: m.name.clone(),
                    backend: "wgpu",
                    stats: Err(e),
                    per_kernel: None,
                },
            },
        };
        rows.push(row);
    }
    // The whole inference as the run time does it: 4 trunks + experts + encoder + the DDIM
    // loop (one submit on wgpu), built on the CPU and moved to the device.
    let qpos = vec![0.0f32; cfg.action.dim];
    let mut actions = vec![0f32; cfg.action.chunk * cfg.action.dim];
    let cpu_policy = || Policy::new(&cfg, &ws, std::slice::from_ref(&frames), 0).map_err(build_err);
    let placed = match &ctx {
        None => Ok((cpu_policy()?, "cpu")),
        Some(ctx) => match cpu_policy()?.to_gpu(ctx) {
            Ok(p) => Ok((p, "wgpu")),
            Err(e) if args.backend == Backend::Auto => {
                eprintln!("policy_inference: on wgpu: {e}; timing it on the CPU instead");
                Ok((cpu_policy()?, "cpu"))
            }
            Err(e) => Err(ModuleError::from(e)),
        },
    };
    rows.push(match placed {
        Ok((mut policy, backend)) => Row {
            name: "policy_inference".to_owned(),
            backend,
            stats: Ok(time(runs, || policy.infer(&frames, &qpos, &mut actions)).map_err(build_err)?),
            per_kernel: None,
        },
        Err(e) => Row {
            name: "policy_inference".to_owned(),
            backend: "wgpu",
            stats: Err(e),
            per_kernel: None,
        },
    });
    report(&args, &cfg, &choice, runs, &rows)?;
    let failed: Vec<String> = rows
        .iter()
        .filter_map(|r| r.stats.as_ref().err().map(|e| format!("{}: {e}", r.name)))
        .collect();
    if failed.is_empty() {
        Ok(())
    } else {
        Err(CliError::Argument(format!(
            "on wgpu: {}",
            failed.join("; ")
        )))
    }
}

fn report(
    args: &BenchArgs,
    cfg: &ModelConfig,
    choice: &Choice,
    runs: usize,
    rows: &[Row],
) -> Result<(), CliError> {
    let threads = threads();
    let (backend, adapter) = match choice {
        Choice::Wgpu(ctx) => ("wgpu", Some(ctx.info.name.clone())),
        Choice::Cpu(_) => ("cpu", None),
    };
    println!(
        "model {}, backend {backend}, {threads} CPU threads, {runs} runs after warm-up",
        cfg.name
    );
    println!(
        "{:<18} {:>8} {:>10} {:>10} {:>10}",
        "module", "backend", "p50 ms", "p99 ms", "max ms"
    );
    for r in rows {
        match &r.stats {
            Ok([p50, p99, max]) => println!(
                "{:<18} {:>8} {p50:>10.3} {p99:>10.3} {max:>10.3}",
                r.name, r.backend
            ),
            Err(e) => println!("{:<18} {:>8} failed: {e}", r.name, r.backend),
        }
    }
    if args.per_kernel {
        print_per_kernel(rows);
    }
    if let Some(path) = &args.json {
        let mut modules = serde_json::Map::new();
        let mut kernels = serde_json::Map::new();
        for r in rows {
            let figures = match &r.stats {
                Ok([p50, p99, max]) => {
                    serde_json::json!({"p50_ms": p50, "p99_ms": p99, "max_ms": max, "backend": r.backend})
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
        let mut doc = serde_json::json!({"modules": modules, "backend": backend, "adapter": adapter, "choice": choice.to_string(), "threads": threads, "model": cfg.name});
        if args.per_kernel {
            doc["per_kernel"] = serde_json::Value::Object(kernels);
        }
        write_json_atomically("--json", path, &doc)?;
    }
    if let Some(path) = &args.png {
        let timed: Vec<Component> = rows
            .iter()
            .filter_map(|r| {
                let [p50_ms, p99_ms, max_ms] = *r.stats.as_ref().ok()?;
                Some(Component {
                    name: r.name.clone(),
                    p50_ms,
                    p99_ms,
                    max_ms,
                    samples_ms: Vec::new(),
                })
            })
            .collect();
        let title = format!("midmoe bench {} {backend} {runs} runs", cfg.name);
        write_latency_chart(path, &title, &timed)?;
    }
    Ok(())
}

fn print_per_kernel(rows: &[Row]) {
    println!();
    println!(
        "{:<18} {:<14} {:>10} {:>7}",
        "module", "op kind", "GPU ms", "share"
    );
    for r in rows {
        match &r.per_kernel {
            None => println!("{:<18} (on the CPU: no kernel timing)", r.name),
            Some(Err(e)) => println!("{:<18} {e}", r.name),
            Some(Ok(kinds)) => {
                let total: f64 = kinds.values().sum();
                for (kind, ms) in kinds {
                    println!(
                        "{:<18} {kind:<14} {ms:>10.3} {:>6.1}%",
                        r.name,
                        100.0 * ms / total.max(1e-12)
                    );
                }
                println!("{:<18} {:<14} {total:>10.3}", r.name, "total");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use models::policy::policy_spec;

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
}
