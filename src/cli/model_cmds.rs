//! `midmoe inspect`, `midmoe forward`, `midmoe bench`, `midmoe quantize`: the models' modules
//! on the CPU kernels or (forward, bench) the WGSL backend.

use std::path::PathBuf;
use std::sync::Arc;

use clap::Args;
use kernels::gpu::Choice;
use models::calibration::CalibrationFile;
use models::config::ModelConfig;
use models::exec::Executor;
use models::frame::{FrameSet, frame_views};
use models::inspect::{parameters_per_module, plan_costs};
use models::modules::module_plan;
use models::npy::NpyArray;
use models::policy::placement::place_policy;
use models::policy::{Frame, Int8Ranges, Policy, policy_spec};
use models::quant::measure_int8_expert;
use models::tuning::Selection;
use models::weights::WeightSet;

use super::kernel_choice::KernelArgs;
use super::{Backend, CliError};

mod bench;
mod bench_system;
pub use bench::{BenchArgs, bench};

impl Backend {
    /// Opens the device when wgpu may be used: `Auto` falls back to the CPU (the choice
    /// says why), `Wgpu` without an adapter is an error.
    fn choose(self) -> Result<Choice, CliError> {
        Ok(kernels::gpu::choose(self.pref())?)
    }
}

/// The model and its weights, shared by the subcommands.
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// Built-in model (tiny, compact, paper, sim) or a config TOML [default: the one the
    /// checkpoint was trained for, else compact].
    #[arg(long)]
    model: Option<String>,
    /// A safetensors checkpoint (default: deterministic seeded weights).
    #[arg(long, value_name = "FILE")]
    weights: Option<PathBuf>,
}

impl ModelArgs {
    fn load(&self) -> Result<(ModelConfig, WeightSet), CliError> {
        let loaded = super::load_model(self.model.as_deref(), self.weights.as_deref())?;
        Ok((loaded.config, loaded.weights))
    }
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// With `--kernels` (or `--tuning`): also build the policy on the CPU and list the form
    /// each convolution shape runs, with the timings it was chosen by.
    #[command(flatten)]
    kernels: KernelArgs,
}

/// Parameters per module, FLOPs per inference and arena bytes.
pub fn inspect(args: InspectArgs) -> Result<(), CliError> {
    let (cfg, ws) = args.model.load()?;
    let spec = policy_spec(&cfg)?;
    let params = parameters_per_module(&spec);
    println!(
        "model {} ({:?} fusion, {} DDIM steps)",
        cfg.name, cfg.fusion, cfg.diffusion.inference_steps
    );
    println!("{:<20} {:>14}", "module", "parameters");
    for (m, n) in &params {
        println!("{m:<20} {n:>14}");
    }
    println!("{:<20} {:>14}", "total", params.values().sum::<usize>());

    let costs = plan_costs(&cfg, &ws).map_err(CliError::Module)?;
    println!();
    println!(
        "{:<14} {:>6} {:>14} {:>14} {:>14}",
        "plan", "runs", "GFLOP/run", "arena bytes", "weight bytes"
    );
    let (mut flops, mut arena) = (0f64, 0usize);
    for c in &costs {
        flops += c.flops * c.runs as f64;
        arena += c.arena_bytes;
        println!(
            "{:<14} {:>6} {:>14.3} {:>14} {:>14}",
            c.name,
            c.runs,
            c.flops * 1e-9,
            c.arena_bytes,
            c.weight_bytes
        );
    }
    println!(
        "FLOPs per inference: {:.2} GFLOP; arena bytes (all plans): {arena}",
        flops * 1e-9
    );
    if args.kernels.kernels.is_some() || args.kernels.tuning.is_some() {
        let session = args
            .kernels
            .policy()?
            .begin(&format!("{cfg:?}"), Selection::Measure)?;
        let frames = frames_or_synthetic(&[], 0..1, cfg.cameras.count)?;
        let views: Vec<Vec<Frame<'_>>> = frames.iter().map(|set| frame_views(set)).collect();
        Policy::build(&cfg, &ws, Int8Ranges::Frames(&views), 0, session.tuning())?;
        println!();
        println!("{}", session.finish()?);
        for line in models::tuning::describe(&session.tuning().choices()) {
            println!("  {line}");
        }
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct ForwardArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// expert{j}, observation, denoise_step or policy.
    #[arg(long)]
    module: String,
    /// Inputs in the module's order (`midmoe forward --module M` without inputs lists them).
    #[arg(long = "input", value_name = "NPY")]
    inputs: Vec<PathBuf>,
    /// Where to write the outputs, in the module's order.
    #[arg(long = "output", value_name = "NPY")]
    outputs: Vec<PathBuf>,
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    backend: Backend,
    /// Seed of the policy's initial DDIM noise (module `policy` without a noise input).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Module `policy`: int8 input ranges from `midmoe quantize --out FILE` (default:
    /// calibrated on the input frames themselves).
    #[arg(long, value_name = "FILE")]
    calibration: Option<PathBuf>,
}

fn read_npy(path: &std::path::Path) -> Result<NpyArray, CliError> {
    NpyArray::read(path).map_err(|e| CliError::Argument(format!("{}: {e}", path.display())))
}

/// Runs one module on NumPy inputs, on the CPU kernels or (a single plan) on wgpu.
pub fn forward(args: ForwardArgs) -> Result<(), CliError> {
    let (cfg, ws) = args.model.load()?;
    if args.module == "policy" {
        return forward_policy(&cfg, &ws, &args);
    }
    let plan = module_plan(&cfg, &ws, &args.module).map_err(CliError::Module)?;
    if args.inputs.len() != plan.inputs.len() {
        let names: Vec<String> = plan
            .inputs
            .iter()
            .map(|(n, id)| format!("{n} {:?}", plan.tensor(*id).shape))
            .collect();
        let outs: Vec<&str> = plan.outputs.iter().map(|(n, _)| n.as_str()).collect();
        return Err(CliError::Argument(format!(
            "{} takes {} inputs (f32 .npy, in this order): {}; it gives: {}",
            args.module,
            plan.inputs.len(),
            names.join(", "),
            outs.join(", ")
        )));
    }
    let mut inputs = Vec::with_capacity(plan.inputs.len());
    for ((name, id), path) in plan.inputs.iter().zip(&args.inputs) {
        let array = read_npy(path)?;
        let want = &plan.tensor(*id).shape;
        if array.len() != want.iter().product::<usize>() {
            return Err(CliError::Argument(format!(
                "{}: shape {:?}, input {name} needs {want:?}",
                path.display(),
                array.shape
            )));
        }
        let values = array
            .to_f32()
            .map_err(|e| CliError::Argument(format!("{}: {e}", path.display())))?;
        inputs.push((name.as_str(), values));
    }
    let choice = args.backend.choose()?;
    if args.backend != Backend::Cpu {
        eprintln!("backend: {choice}");
    }
    let input_err = |e: models::exec_cpu::ExecError| CliError::Argument(e.to_string());
    let backend = match choice {
        Choice::Wgpu(_) => "wgpu",
        Choice::Cpu(_) => "cpu",
    };
    let device_err = |e: String| CliError::Argument(format!("{} on {backend}: {e}", args.module));
    let mut ex = Executor::on(&choice, Arc::clone(&plan)).map_err(|e| device_err(e.to_string()))?;
    for (name, values) in &inputs {
        ex.set_input(name, values).map_err(input_err)?;
    }
    ex.run().map_err(|e| device_err(models::with_sources(&e)))?;
    let outputs: Vec<Vec<f32>> = plan
        .outputs
        .iter()
        .map(|(_, id)| ex.output_id(*id).unwrap_or(&[]).to_vec())
        .collect();
    for (((name, id), values), path) in plan.outputs.iter().zip(&outputs).zip(&args.outputs) {
        let shape = plan.tensor(*id).shape.clone();
        NpyArray::from_f32(&shape, values)
            .write(path)
            .map_err(|e| CliError::Argument(e.to_string()))?;
        eprintln!("{name} {shape:?} -> {}", path.display());
    }
    Ok(())
}

/// `policy`: one uint8 HWC frame per camera, then qpos `[14]`, optionally the initial noise
/// `[chunk, 14]`; writes the action chunk.
fn forward_policy(cfg: &ModelConfig, ws: &WeightSet, args: &ForwardArgs) -> Result<(), CliError> {
    let n = cfg.cameras.count;
    if args.inputs.len() != n + 1 && args.inputs.len() != n + 2 {
        return Err(CliError::Argument(format!(
            "policy takes {n} camera frames (uint8 HWC .npy), qpos [{}] and optionally the initial noise [{}, {}]",
            cfg.action.dim, cfg.action.chunk, cfg.action.dim
        )));
    }
    let frames_np = args.inputs[..n]
        .iter()
        .map(|p| read_npy(p))
        .collect::<Result<Vec<_>, _>>()?;
    let mut frames = Vec::with_capacity(n);
    for (a, path) in frames_np.iter().zip(&args.inputs) {
        let data = a
            .to_u8()
            .map_err(|e| CliError::Argument(format!("{}: {e}", path.display())))?;
        match a.shape.as_slice() {
            [h, w, 3] => frames.push(Frame {
                data,
                height: *h,
                width: *w,
            }),
            other => {
                return Err(CliError::Argument(format!(
                    "{}: shape {other:?}, a camera frame is [height, width, 3]",
                    path.display()
                )));
            }
        }
    }
    let qpos = read_npy(&args.inputs[n])?
        .to_f32()
        .map_err(|e| CliError::Argument(e.to_string()))?;
    let file = match &args.calibration {
        Some(path) => Some(CalibrationFile::load(path, &cfg.name).map_err(CliError::Calibration)?),
        None => None,
    };
    let build = || match &file {
        Some(file) => Policy::with_calibration_file(cfg, ws, file, args.seed),
        None => Policy::new(cfg, ws, &[frames.clone()], args.seed),
    };
    // Built (and calibrated) on the CPU, then moved to the device when the backend says so.
    let (mut policy, placement) = place_policy(args.backend.pref(), build)?;
    if args.backend != Backend::Cpu {
        eprintln!("policy on {placement}");
    }
    let mut actions = vec![0f32; cfg.action.chunk * cfg.action.dim];
    match args.inputs.get(n + 1) {
        Some(path) => {
            let noise = read_npy(path)?
                .to_f32()
                .map_err(|e| CliError::Argument(e.to_string()))?;
            if noise.len() != actions.len() {
                return Err(CliError::Argument(format!(
                    "{}: noise must hold {} values",
                    path.display(),
                    actions.len()
                )));
            }
            actions.copy_from_slice(&noise);
            policy.observe(&frames, &qpos)?;
            policy.sample(&mut actions)?;
        }
        None => policy.infer(&frames, &qpos, &mut actions)?,
    }
    if let Some(path) = args.outputs.first() {
        NpyArray::from_f32(&[cfg.action.chunk, cfg.action.dim], &actions)
            .write(path)
            .map_err(|e| CliError::Argument(e.to_string()))?;
        eprintln!(
            "actions [{}, {}] -> {}",
            cfg.action.chunk,
            cfg.action.dim,
            path.display()
        );
    }
    Ok(())
}

#[derive(Debug, Args)]
pub struct QuantizeArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Calibration observations: uint8 .npy files, `[H, W, 3]` (used for every camera) or
    /// `[cameras, H, W, 3]` (one frame per camera) (default: 4 built-in synthetic ones — use
    /// real frames from your robot's cameras).
    #[arg(long = "calibration", value_name = "NPY")]
    calibration: Vec<PathBuf>,
    /// Held-out frames to measure int8 against f32 on (default: 2 built-in synthetic frames).
    #[arg(long = "held-out", value_name = "NPY")]
    held_out: Vec<PathBuf>,
    /// Write the calibration (the input range of every int8 convolution of the experts and,
    /// when the config says `int8_trunks`, the camera trunks) for `midmoe run --calibration`.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

/// Observations from .npy files — `[H, W, 3]` (the same frame for every camera) or
/// `[cameras, H, W, 3]` (one per camera) — or built-in synthetic ones.
fn frames_or_synthetic(
    paths: &[PathBuf],
    synthetic: std::ops::Range<usize>,
    cameras: usize,
) -> Result<Vec<FrameSet>, CliError> {
    if paths.is_empty() {
        return Ok(synthetic
            .map(|i| {
                (0..cameras)
                    .map(|c| {
                        let name = format!("quantize.frame.{i}.{c}");
                        let data = models::weights::deterministic_u8(&name, 480 * 640 * 3);
                        (data, 480, 640)
                    })
                    .collect()
            })
            .collect());
    }
    paths
        .iter()
        .map(|p| {
            let a = read_npy(p)?;
            let bytes = a
                .to_u8()
                .map_err(|e| CliError::Argument(format!("{}: {e}", p.display())))?;
            match a.shape.as_slice() {
                [h, w, 3] | [_, h, w, 3] if *h == 0 || *w == 0 => Err(CliError::Argument(format!(
                    "{}: shape {:?}: a frame needs at least one pixel",
                    p.display(),
                    a.shape
                ))),
                [h, w, 3] => Ok(vec![(bytes.to_vec(), *h, *w); cameras]),
                [c, h, w, 3] if *c == cameras => Ok(bytes
                    .chunks_exact(h * w * 3)
                    .map(|f| (f.to_vec(), *h, *w))
                    .collect()),
                other => Err(CliError::Argument(format!(
                    "{}: shape {other:?}; a frame is [height, width, 3] or [{cameras}, height, width, 3] (one per camera)",
                    p.display()
                ))),
            }
        })
        .collect()
}

/// Calibrates the int8 experts and reports their accuracy against f32.
pub fn quantize(args: QuantizeArgs) -> Result<(), CliError> {
    let (cfg, ws) = args.model.load()?;
    let cameras = cfg.cameras.count;
    let calib = frames_or_synthetic(&args.calibration, 0..4, cameras)?;
    let held = frames_or_synthetic(&args.held_out, 100..102, cameras)?;
    let calib_views: Vec<Vec<Frame<'_>>> = calib.iter().map(|set| frame_views(set)).collect();
    let held_views: Vec<Vec<Frame<'_>>> = held.iter().map(|set| frame_views(set)).collect();
    println!(
        "{:<10} {:>6} {:>14} {:>14} {:>10} {:>10}",
        "expert", "convs", "f32 bytes", "int8 bytes", "cosine", "max err"
    );
    for (j, e) in cfg.experts.iter().enumerate() {
        if !e.int8 {
            continue;
        }
        let m =
            measure_int8_expert(&cfg, &ws, j, &calib_views, &held_views).map_err(CliError::Int8)?;
        println!(
            "{:<10} {:>6} {:>14} {:>14} {:>10.6} {:>10.3}",
            format!("expert{j}"),
            m.convs,
            m.f32_weight_bytes,
            m.int8_weight_bytes,
            m.worst_cosine,
            m.worst_error
        );
    }
    if let Some(path) = &args.out {
        // The whole policy's calibration (experts and, where the config says so, the camera
        // trunks), as `midmoe run --calibration` reads it.
        let policy = Policy::new(&cfg, &ws, &calib_views, 0)?;
        policy
            .calibration()
            .save(path)
            .map_err(CliError::Calibration)?;
        println!(
            "calibration of {} plans on {} frame sets written to {}",
            policy.calibration().plans.len(),
            calib.len(),
            path.display()
        );
    }
    Ok(())
}
