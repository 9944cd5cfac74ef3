//! `midmoe eval`: the seed's sensitivity table for a model — the Sensitivity Score of every
//! expert (mean adherence of its representation to the achieved trajectory τ, lower =
//! followed more closely) and the Robustness Index RI(σ) (mean over `m` seeded noise
//! realisations of P_perturbed / P_0, with ε ~ N(0, σ²) added to every expert output).
//!
//! Two modes:
//! - offline (`--dataset DIR`, ALOHA HDF5 episodes; feature `hdf5`): see [`offline`];
//! - closed loop (default): the runtime on the simulated bus; see [`closed_loop`].
//!
//! Printed like the seed's table (one row per `--model`, one column per representation's
//! SS, then RI), written as JSON with `--json FILE` (`{"rows": [EvalReport, …]}`) and as PNG
//! plots of each expert's representation against τ on the camera image with `--plots DIR`.
//! `--backend` places the experts and the policy as `midmoe run` does (default: the CPU).
//!
//! Units: SS is in the metrics' units — normalised image coordinates (plus 0.1 × radians
//! for the grasp plan and λ × metres for the depth trace), so it does not depend on the
//! image size; see `models::metrics`.

mod closed_loop;
#[cfg(feature = "hdf5")]
mod episodes;
#[cfg(feature = "hdf5")]
mod offline;
mod plots;
mod report;
mod score;
mod success;

use std::path::PathBuf;

use clap::Args;
use models::config::ModelConfig;
use models::geometry::{GeometryError, RigConfig};
use models::metrics::{MetricError, SEED_LAMBDA_DEPTH};
use models::policy::placement::PlacementError;
use models::policy::{PolicyError, policy_spec};
use models::weights::WeightSet;

use super::CliError;
use super::model_cmds::Backend;
pub use report::{EvalReport, EvalTable};

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Built-in model (tiny, compact, paper) or a config TOML; repeat for one table row per
    /// model (e.g. the three fusion variants).
    #[arg(long, default_value = "compact")]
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
    #[arg(long, default_value_t = success::DEFAULT_SUCCESS_RADIUS_M)]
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

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("--sigma must be a finite number ≥ 0, got {0}")]
    Sigma(f64),
    #[error("--realisations must be at least 1")]
    NoRealisations,
    #[error("--{0} must be at least 1")]
    ZeroCount(&'static str),
    #[error("--duration must be a positive number of seconds, got {0}")]
    Duration(f64),
    #[error("--success-radius must be a positive number of metres, got {0}")]
    Radius(f64),
    #[error("--lambda-depth must be finite and ≥ 0, got {0}")]
    LambdaDepth(f32),
    #[error("--dataset {path}: {why}")]
    Dataset { path: PathBuf, why: String },
    #[error("--rig {path}: {why}")]
    Rig { path: PathBuf, why: String },
    #[error(
        "the model's expert {expert} looks at camera {camera}; the rig names cameras 0..{cameras}"
    )]
    ExpertCamera {
        expert: usize,
        camera: usize,
        cameras: usize,
    },
    #[error("{0}")]
    Model(String),
    #[error("policy")]
    Placement(#[from] PlacementError<PolicyError>),
    #[error("--{what}: {got} given for {models} --model(s); give none or one per model")]
    PerModel {
        what: &'static str,
        got: usize,
        models: usize,
    },
    #[error("geometry: {0}")]
    Geometry(#[from] GeometryError),
    #[error("metric: {0}")]
    Metric(#[from] MetricError),
    #[cfg_attr(not(feature = "hdf5"), allow(dead_code))]
    #[error("episode {path}: {why}")]
    Episode { path: PathBuf, why: String },
    #[error("run {run}")]
    Run {
        run: usize,
        #[source]
        source: Box<EvalError>,
    },
    #[error(transparent)]
    Launch(#[from] runtime::launch::LaunchError),
    #[error("interrupted (Ctrl-C)")]
    Interrupted,
    #[error("the run returned no record")]
    NoRecord,
    #[error("{what} {path}: {why}")]
    Output {
        what: &'static str,
        path: PathBuf,
        why: String,
    },
    #[cfg_attr(feature = "hdf5", allow(dead_code))]
    #[error(
        "--dataset: this midmoe was built without HDF5 support (build with --features hdf5; needs libhdf5-dev)"
    )]
    NoHdf5,
}

/// The validated options both modes share.
pub(crate) struct EvalSetup {
    pub cfg: ModelConfig,
    pub weights: WeightSet,
    /// Where `weights` came from.
    pub weights_origin: runtime::launch::WeightsOrigin,
    pub rig: RigConfig,
    pub sigma: f32,
    pub realisations: usize,
    pub seed: u64,
    pub horizon_stride: usize,
    pub lambda_depth: f32,
    pub label: String,
    pub plots: Option<PathBuf>,
    pub plot_frames: usize,
    pub backend: Backend,
}

pub fn run(args: EvalArgs) -> Result<(), CliError> {
    let table = evaluate(&args).map_err(CliError::Eval)?;
    print!("{}", table.table());
    let mut notes: Vec<&String> = table.rows.iter().flat_map(|r| &r.notes).collect();
    notes.dedup();
    for note in notes {
        println!("note: {note}");
    }
    if let Some(path) = &args.json {
        report::write_json(path, &table).map_err(CliError::Eval)?;
        println!("json: {}", path.display());
    }
    if let Some(dir) = &args.plots {
        let n: usize = table.rows.iter().map(|r| r.plots.len()).sum();
        println!("plots: {n} in {}", dir.display());
    }
    Ok(())
}

fn evaluate(args: &EvalArgs) -> Result<EvalTable, EvalError> {
    if !(args.sigma.is_finite() && args.sigma >= 0.0) {
        return Err(EvalError::Sigma(args.sigma));
    }
    if args.realisations == 0 {
        return Err(EvalError::NoRealisations);
    }
    if args.stride == 0 {
        return Err(EvalError::ZeroCount("stride"));
    }
    if args.horizon_stride == 0 {
        return Err(EvalError::ZeroCount("horizon-stride"));
    }
    let lambda_depth = args.lambda_depth;
    if !(lambda_depth.is_finite() && lambda_depth >= 0.0) {
        return Err(EvalError::LambdaDepth(lambda_depth));
    }
    if let Some(path) = &args.dataset
        && !path.exists()
    {
        return Err(EvalError::Dataset {
            path: path.clone(),
            why: "no such file or directory".into(),
        });
    }
    if let Some(path) = &args.json
        && let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        return Err(EvalError::Output {
            what: "--json",
            path: path.clone(),
            why: format!("directory {} does not exist", dir.display()),
        });
    }
    let models = args.model.len();
    for (what, got) in [("weights", args.weights.len()), ("label", args.label.len())] {
        if got != 0 && got != models {
            return Err(EvalError::PerModel { what, got, models });
        }
    }
    // Every config before any run, so a typo in the last --model fails at once.
    let cfgs = args
        .model
        .iter()
        .map(|m| ModelConfig::load(m).map_err(|e| EvalError::Model(e.to_string())))
        .collect::<Result<Vec<_>, _>>()?;
    let rig = match &args.rig {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| EvalError::Rig {
                path: path.clone(),
                why: e.to_string(),
            })?;
            RigConfig::from_toml_str(&text).map_err(|e| EvalError::Rig {
                path: path.clone(),
                why: e.to_string(),
            })?
        }
        None => RigConfig::aloha(),
    };
    if args.dataset.is_none() {
        if !(args.duration.is_finite() && args.duration > 0.0) {
            return Err(EvalError::Duration(args.duration));
        }
        if !(args.success_radius.is_finite() && args.success_radius > 0.0) {
            return Err(EvalError::Radius(args.success_radius));
        }
    }
    let camera_size = runtime::observe::parse_camera_size(&args.camera_size)
        .map_err(|e| EvalError::Model(e.to_string()))?;
    let mut rows = Vec::with_capacity(models);
    for (i, cfg) in cfgs.into_iter().enumerate() {
        let label = args
            .label
            .get(i)
            .cloned()
            .unwrap_or_else(|| cfg.name.clone());
        let setup = model_setup(args, cfg, i, label, &rig, lambda_depth)?;
        rows.push(match &args.dataset {
            Some(path) => offline_mode(&setup, path, args.stride)?,
            None => {
                let options = closed_loop::ClosedLoopOptions {
                    duration_s: args.duration,
                    camera_size,
                    expert_hz: args.expert_hz,
                    success_radius_m: args.success_radius,
                };
                closed_loop::evaluate(&setup, &options)?
            }
        });
    }
    Ok(EvalTable { rows })
}

/// The setup of model `i`: its weights, its plot directory (`--plots DIR`, or `DIR/LABEL`
/// when several models share the table).
fn model_setup(
    args: &EvalArgs,
    cfg: ModelConfig,
    i: usize,
    label: String,
    rig: &RigConfig,
    lambda_depth: f32,
) -> Result<EvalSetup, EvalError> {
    let cameras = runtime::observe::ALOHA_CAMERA_NAMES.len();
    if let Some((j, e)) = cfg
        .experts
        .iter()
        .enumerate()
        .find(|(_, e)| e.camera >= cameras)
    {
        return Err(EvalError::ExpertCamera {
            expert: j,
            camera: e.camera,
            cameras,
        });
    }
    let weights = match args.weights.get(i) {
        Some(path) => WeightSet::load(path).map_err(|e| EvalError::Model(e.to_string()))?,
        None => {
            let spec = policy_spec(&cfg).map_err(|e| EvalError::Model(e.to_string()))?;
            WeightSet::deterministic(&spec)
        }
    };
    let weights_origin = match args.weights.get(i) {
        Some(path) => runtime::launch::WeightsOrigin::Checkpoint(path.clone()),
        None => runtime::launch::WeightsOrigin::Seeded,
    };
    let plots = args.plots.as_ref().map(|dir| {
        if args.model.len() > 1 {
            dir.join(sanitise(&label))
        } else {
            dir.clone()
        }
    });
    if let Some(dir) = &plots {
        std::fs::create_dir_all(dir).map_err(|e| EvalError::Output {
            what: "--plots",
            path: dir.clone(),
            why: e.to_string(),
        })?;
    }
    Ok(EvalSetup {
        label,
        cfg,
        weights,
        weights_origin,
        rig: rig.clone(),
        sigma: args.sigma as f32,
        realisations: args.realisations,
        seed: args.seed,
        horizon_stride: args.horizon_stride,
        lambda_depth,
        plots,
        plot_frames: args.plot_frames,
        backend: args.backend,
    })
}

/// A label as a directory name: letters, digits, `-`, `_` and `.`; anything else `_`.
fn sanitise(label: &str) -> String {
    let s: String = label
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() || s.chars().all(|c| c == '.') {
        "model".to_owned()
    } else {
        s
    }
}

#[cfg(feature = "hdf5")]
fn offline_mode(
    setup: &EvalSetup,
    path: &std::path::Path,
    stride: usize,
) -> Result<EvalReport, EvalError> {
    offline::evaluate(setup, path, stride)
}

#[cfg(not(feature = "hdf5"))]
fn offline_mode(
    _setup: &EvalSetup,
    _path: &std::path::Path,
    _stride: usize,
) -> Result<EvalReport, EvalError> {
    Err(EvalError::NoHdf5)
}

/// The seed of noise stream `stream` of realisation `r` (0 = unperturbed): independent
/// streams from one user seed (SplitMix64's finaliser over the three).
pub(crate) fn stream_seed(seed: u64, r: usize, stream: usize) -> u64 {
    let mut z = seed
        ^ (r as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (stream as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
