//! `midmoe eval`: the seed's sensitivity table for a model (crate `midmoe_eval`) — the
//! Sensitivity Score of every expert and the Robustness Index RI(σ).
//!
//! Printed like the seed's table (one row per `--model`, one column per representation's
//! SS, then RI), written as JSON with `--json FILE` (`{"rows": [EvalReport, …]}`) and as PNG
//! plots of each expert's representation against τ on the camera image with `--plots DIR`.
//! `--backend` places the experts and the policy as `midmoe run` does (default: the CPU).

use std::path::PathBuf;

use clap::Args;
use midmoe_eval::{DEFAULT_SUCCESS_RADIUS_M, EvalOptions};
use models::metrics::SEED_LAMBDA_DEPTH;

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
    /// file). Without it: closed loop on the simulated bus.
    #[arg(long, value_name = "DIR")]
    dataset: Option<PathBuf>,
    /// σ of the Robustness Index's Gaussian noise on every expert output (the seed: 0.1).
    #[arg(long, default_value_t = 0.1)]
    sigma: f64,
    /// Noise realisations m of the Robustness Index.
    #[arg(long, default_value_t = 3)]
    realisations: usize,
    /// Seed of the noise (and of the DDIM initial noise and the simulated cameras).
    #[arg(long, default_value_t = 0)]
    seed: u64,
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
    /// Closed loop: synthetic camera size, HEIGHTxWIDTH.
    #[arg(long, value_name = "HxW", default_value = "480x640")]
    camera_size: String,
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
        let camera_size = runtime::observe::parse_camera_size(&self.camera_size)
            .map_err(|e| CliError::Argument(format!("eval: {e}")))?;
        Ok(EvalOptions {
            models: self.model,
            weights: self.weights,
            backend: self.backend.pref(),
            dataset: self.dataset,
            sigma: self.sigma,
            realisations: self.realisations,
            seed: self.seed,
            stride: self.stride,
            horizon_stride: self.horizon_stride,
            lambda_depth: self.lambda_depth,
            rig: self.rig,
            duration_s: self.duration,
            camera_size,
            expert_hz: self.expert_hz,
            success_radius_m: self.success_radius,
            json: self.json,
            plots: self.plots,
            plot_frames: self.plot_frames,
            labels: self.label,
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
    if let Some(dir) = &opts.plots {
        let n: usize = table.rows.iter().map(|r| r.plots.len()).sum();
        println!("plots: {n} in {}", dir.display());
    }
    Ok(())
}
