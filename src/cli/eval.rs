//! `midmoe eval`: the seed's sensitivity table for a model (crate `midmoe_eval`) — the
//! Sensitivity Score of every expert and the Robustness Index RI(σ).
//!
//! Printed like the seed's table (one row per `--model`, one column per representation's
//! SS, then RI), written as JSON with `--json FILE` (`{"rows": [EvalReport, …]}`) and as PNG
//! plots of each expert's representation against τ on the camera image with `--plots DIR`.
//! `--backend` places the experts and the policy as `midmoe run` does (default: the CPU).

use std::path::PathBuf;

use clap::Args;
use midmoe_eval::{DEFAULT_SUCCESS_RADIUS_M, EvalOptions, WorldEval};
use midmoe_world::task::Task;
use models::metrics::SEED_LAMBDA_DEPTH;
use runtime::chunk::Blend;

use super::{Backend, CliError};

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Built-in model (tiny, compact, paper, sim) or a config TOML; repeat for one table row per
    /// model (e.g. the three fusion variants) [default: each checkpoint's own config, else
    /// compact].
    #[arg(long)]
    model: Vec<String>,
    /// A safetensors checkpoint of the whole policy, one per --model in order (default:
    /// deterministic seeded weights).
    #[arg(long, value_name = "FILE")]
    weights: Vec<PathBuf>,
    /// Which backend runs the experts and the policy: cpu, wgpu (any adapter, lavapipe
    /// included) or auto (wgpu on a real GPU, else the CPU).
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    backend: Backend,
    /// Offline over recorded episodes: a directory of ALOHA-layout HDF5 files (or one
    /// file). Without it and --world: closed loop on the simulated bus.
    #[arg(long, value_name = "DIR", conflicts_with = "world")]
    dataset: Option<PathBuf>,
    /// Closed loop in the simulated world on this task (lift, transfer_cube, insertion):
    /// --episodes seeded episodes per model; P is the task success rate.
    #[arg(long, value_name = "TASK")]
    world: Option<String>,
    /// With --world: episodes per model (seeds --seed, --seed + 1, …).
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// With --world: the world on wall time, the policy at its real speed (hardware in the
    /// loop) instead of lockstep.
    #[arg(long)]
    real_time: bool,
    /// With --world: each episode's result, record and failure strip go here (an
    /// evaluation interrupted resumes from them).
    #[arg(long, value_name = "DIR", default_value = "eval-out")]
    out: PathBuf,
    /// With --world: chunk blending (none, ensemble, crossfade) [default: the run's].
    #[arg(long)]
    blend: Option<String>,
    /// With --world in lockstep: the emulated policy latency, ms [default: the run's].
    #[arg(long, value_name = "MS")]
    policy_latency_ms: Option<f64>,
    /// With --world: every part of the policy in f32 (the experts' and trunks' int8 off).
    #[arg(long = "f32")]
    all_f32: bool,
    /// With --world: int8 input ranges (`midmoe quantize --out`), one per --weights in
    /// order [default: CHECKPOINT.calibration.json beside each checkpoint where there is
    /// one, else calibrated on each episode's first frames].
    #[arg(long, value_name = "FILE")]
    calibration: Vec<PathBuf>,
    /// σ of the Robustness Index's Gaussian noise on every expert output (the seed: 0.1).
    #[arg(long, default_value_t = 0.1)]
    sigma: f64,
    /// Noise realisations m of the Robustness Index (--world: each reruns every episode
    /// with the probe on; 0: clean episodes only, no RI).
    #[arg(long, default_value_t = 3)]
    realisations: usize,
    /// Seed of the noise (and of the DDIM initial noise and the simulated cameras); with
    /// --world the first episode's seed [default: 0; --world: the first evaluation seed,
    /// 1000000].
    #[arg(long)]
    seed: Option<u64>,
    /// Offline: run the policy for RI on every Nth frame (SS uses every frame).
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Timesteps between the points of τ (10 points; the seed: one every 10).
    #[arg(long, default_value_t = 10)]
    horizon_stride: usize,
    /// λ of the depth-aware trace's adherence (metres of depth error to normalised image
    /// distance; models::metrics::SEED_LAMBDA_DEPTH).
    #[arg(long, default_value_t = SEED_LAMBDA_DEPTH)]
    lambda_depth: f32,
    /// The rig (arm bases, cameras) as TOML (default: ALOHA at 640×480).
    #[arg(long, value_name = "FILE")]
    rig: Option<PathBuf>,
    /// Closed loop: seconds per run (one unperturbed, then one per realisation).
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Closed loop: camera size, HEIGHTxWIDTH [default: 480x640; --world: the model's].
    #[arg(long, value_name = "HxW")]
    camera_size: Option<String>,
    /// Closed loop: expert rate, Hz (0: every camera frame).
    #[arg(long, default_value_t = 5.0)]
    expert_hz: f64,
    /// Closed loop: a run succeeds only if both end effectors end within this many metres of
    /// their start pose (and no protective safety action, joints within limits).
    #[arg(long, default_value_t = DEFAULT_SUCCESS_RADIUS_M)]
    success_radius: f64,
    /// Write the results as JSON here.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Write PNG plots of representations against τ into this directory.
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
    /// How many frames to plot (each expert gets one plot per frame).
    #[arg(long, default_value_t = 3)]
    plot_frames: usize,
    /// The table's row labels, one per --model [default: the model's name].
    #[arg(long)]
    label: Vec<String>,
}

impl EvalArgs {
    /// The crate's options; parses the words (`--camera-size`).
    fn options(self) -> Result<EvalOptions, CliError> {
        let camera_size = self
            .camera_size
            .as_deref()
            .map(runtime::observe::parse_camera_size)
            .transpose()
            .map_err(|e| CliError::Argument(format!("eval: {e}")))?;
        let world = match &self.world {
            Some(task) => {
                let task = task
                    .parse::<Task>()
                    .map_err(|e| CliError::Argument(format!("--world: {e}")))?;
                if self.episodes == 0 {
                    return Err(CliError::Argument("--episodes must be at least 1".into()));
                }
                let blend = self
                    .blend
                    .as_deref()
                    .map(str::parse::<Blend>)
                    .transpose()
                    .map_err(|e| CliError::Argument(format!("--blend: {e}")))?;
                if let Some(ms) = self.policy_latency_ms
                    && !(ms.is_finite() && ms >= 0.0)
                {
                    return Err(CliError::Argument(format!(
                        "--policy-latency-ms must be a finite number ≥ 0, got {ms}"
                    )));
                }
                if self.real_time && self.policy_latency_ms.is_some() {
                    return Err(CliError::Argument(
                        "--policy-latency-ms emulates latency in lockstep; --real-time runs at the policy's own".into(),
                    ));
                }
                let models = self.model.len().max(self.weights.len()).max(1);
                if self.all_f32 && !self.calibration.is_empty() {
                    return Err(CliError::Argument(
                        "--calibration gives int8 ranges; --f32 runs no int8 part".into(),
                    ));
                }
                let calibration = match self.calibration.len() {
                    // Nothing is int8 in f32.
                    _ if self.all_f32 => vec![None; models],
                    // `midmoe quantize`'s file beside each checkpoint, where there is one.
                    0 => (0..models)
                        .map(|i| {
                            self.weights
                                .get(i)
                                .map(|w| w.with_extension("calibration.json"))
                                .filter(|p| p.is_file())
                        })
                        .collect(),
                    n if n == models => self.calibration.iter().cloned().map(Some).collect(),
                    n => {
                        return Err(CliError::Argument(format!(
                            "--calibration: {n} given for {models} model(s); give none or one per --weights"
                        )));
                    }
                };
                Some(WorldEval {
                    task,
                    episodes: self.episodes,
                    first_seed: self.seed.unwrap_or(Task::eval_seed(0)),
                    real_time: self.real_time,
                    out: self.out.clone(),
                    blend,
                    policy_latency_ms: self.policy_latency_ms,
                    camera_size,
                    calibration,
                    f32: self.all_f32,
                })
            }
            None => {
                for (flag, given) in [
                    ("--real-time", self.real_time),
                    ("--blend", self.blend.is_some()),
                    ("--policy-latency-ms", self.policy_latency_ms.is_some()),
                    ("--calibration", !self.calibration.is_empty()),
                    ("--f32", self.all_f32),
                ] {
                    if given {
                        return Err(CliError::Argument(format!("{flag} needs --world")));
                    }
                }
                None
            }
        };
        Ok(EvalOptions {
            models: self.model,
            weights: self.weights,
            backend: self.backend.pref(),
            dataset: self.dataset,
            sigma: self.sigma,
            realisations: self.realisations,
            seed: self.seed.unwrap_or(0),
            stride: self.stride,
            horizon_stride: self.horizon_stride,
            lambda_depth: self.lambda_depth,
            rig: self.rig,
            duration_s: self.duration,
            camera_size: camera_size.unwrap_or((480, 640)),
            expert_hz: self.expert_hz,
            success_radius_m: self.success_radius,
            json: self.json,
            plots: self.plots,
            plot_frames: self.plot_frames,
            labels: self.label,
            world,
        })
    }
}

pub fn run(args: EvalArgs) -> Result<(), CliError> {
    let opts = args.options()?;
    let table = midmoe_eval::evaluate(&opts)?;
    print!("{}", table.table());
    let mut notes: Vec<&String> = table.rows.iter().flat_map(|r| &r.notes).collect();
    notes.dedup();
    for note in notes {
        println!("note: {note}");
    }
    if let Some(path) = &opts.json {
        midmoe_eval::write_json(path, &table)?;
        println!("json: {}", path.display());
    }
    if let Some(chart) = &table.chart {
        println!("chart: {}", chart.display());
    }
    if let Some(dir) = &opts.plots {
        let n: usize = table.rows.iter().map(|r| r.plots.len()).sum();
        println!("plots: {n} in {}", dir.display());
    }
    Ok(())
}
