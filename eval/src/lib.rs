#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

// Bottom up: `error` and `setup` are the leaves; `world_result` < `report` < `score` <
// `plots` < `strip`; `success` over `report`; the three modes over them; this file, which
// checks the options and picks the mode, on top. No module imports from one above it.
mod closed_loop;
#[cfg(feature = "hdf5")]
mod episodes;
mod error;
#[cfg(feature = "hdf5")]
mod offline;
mod plots;
mod report;
mod score;
mod setup;
mod strip;
mod success;
mod world_loop;
mod world_result;

use std::path::PathBuf;

use kernels::gpu::BackendPref;
use models::geometry::RigConfig;

use setup::{EvalSetup, sanitise};

pub use error::EvalError;
pub use report::{EvalReport, EvalTable, ExpertScore, Robustness, RunOutcome, write_json};
pub use runtime::success::DEFAULT_SUCCESS_RADIUS_M;
pub use success::wilson_interval;
pub use world_loop::{SMOOTHING_TAPS, WorldEval, rms_jerk};
pub use world_result::{EpisodeResult, PerturbedRate, WorldResult};

/// What to evaluate and how: one table row per entry of `models`. The error messages name
/// the `midmoe eval` flags these options come from.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Built-in model names (tiny, compact, paper, sim) or config TOML paths, one row each;
    /// empty: one row per checkpoint with the config it carries (or the default model).
    pub models: Vec<String>,
    /// A safetensors checkpoint of the whole policy per model, in order; empty: the
    /// deterministic seeded weights.
    pub weights: Vec<PathBuf>,
    /// Where the experts and the policy run.
    pub backend: BackendPref,
    /// Offline over recorded episodes: a directory of ALOHA-layout HDF5 files (or one
    /// file). `None`: closed loop on the simulated bus.
    pub dataset: Option<PathBuf>,
    /// σ of the Robustness Index's Gaussian noise on every expert output.
    pub sigma: f64,
    /// Noise realisations m of the Robustness Index.
    pub realisations: usize,
    /// Seed of the noise (and of the DDIM initial noise and the simulated cameras).
    pub seed: u64,
    /// Offline: run the policy for RI on every Nth frame (SS uses every frame).
    pub stride: usize,
    /// Timesteps between the points of τ.
    pub horizon_stride: usize,
    /// λ of the depth-aware trace's adherence (metres of depth error to normalised image
    /// distance).
    pub lambda_depth: f32,
    /// The rig (arm bases, cameras) as a TOML file; `None`: ALOHA at 640×480.
    pub rig: Option<PathBuf>,
    /// Closed loop: seconds per run (one unperturbed, then one per realisation).
    pub duration_s: f64,
    /// Closed loop: synthetic camera size, (height, width).
    pub camera_size: (usize, usize),
    /// Closed loop: expert rate, Hz (0: every camera frame).
    pub expert_hz: f64,
    /// Closed loop: a run succeeds only if both end effectors end within this many metres
    /// of their start pose (and no protective safety action, joints within limits).
    pub success_radius_m: f64,
    /// Where the caller will write the JSON: its directory is checked before any run.
    pub json: Option<PathBuf>,
    /// Write PNG plots of representations against τ into this directory (a subdirectory
    /// per label when several models share the table).
    pub plots: Option<PathBuf>,
    /// How many frames to plot (each expert gets one plot per frame).
    pub plot_frames: usize,
    /// The table's row labels, one per model; empty: the models' names.
    pub labels: Vec<String>,
    /// Closed loop in the simulated world instead of the simulated bus.
    pub world: Option<WorldEval>,
}

/// Evaluates every model of `opts` in order (all options checked, all configs loaded,
/// before the first run): one row of the table each.
pub fn evaluate(opts: &EvalOptions) -> Result<EvalTable, EvalError> {
    if !(opts.sigma.is_finite() && opts.sigma >= 0.0) {
        return Err(EvalError::Sigma(opts.sigma));
    }
    // In the world, no realisation means no perturbed episodes (and no RI).
    if opts.realisations == 0 && opts.world.is_none() {
        return Err(EvalError::NoRealisations);
    }
    if opts.stride == 0 {
        return Err(EvalError::ZeroCount("stride"));
    }
    if opts.horizon_stride == 0 {
        return Err(EvalError::ZeroCount("horizon-stride"));
    }
    let lambda_depth = opts.lambda_depth;
    if !(lambda_depth.is_finite() && lambda_depth >= 0.0) {
        return Err(EvalError::LambdaDepth(lambda_depth));
    }
    if let Some(path) = &opts.dataset
        && !path.exists()
    {
        return Err(EvalError::Dataset {
            path: path.clone(),
            why: "no such file or directory".into(),
        });
    }
    if let Some(path) = &opts.json
        && let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        return Err(EvalError::Output {
            what: "--json",
            path: path.clone(),
            why: format!("directory {} does not exist", dir.display()),
        });
    }
    // No --model: one row per checkpoint with the config it carries (or the default model).
    let models = if opts.models.is_empty() {
        opts.weights.len().max(1)
    } else {
        opts.models.len()
    };
    for (what, got) in [
        ("weights", opts.weights.len()),
        ("label", opts.labels.len()),
    ] {
        if got != 0 && got != models {
            return Err(EvalError::PerModel { what, got, models });
        }
    }
    // Every model and checkpoint before any run, so a typo in the last one fails at once.
    let loaded = (0..models)
        .map(|i| {
            models::checkpoint::load(
                opts.models.get(i).map(String::as_str),
                opts.weights.get(i).map(PathBuf::as_path),
            )
            .map_err(|e| EvalError::Model(models::with_sources(&e)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(w) = &opts.world {
        for (l, path) in loaded.iter().zip(&w.calibration) {
            if let Some(path) = path {
                world_loop::load_calibration(path, &l.config.name)?;
            }
        }
    }
    let rig = match &opts.rig {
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
    if opts.dataset.is_none() {
        if !(opts.duration_s.is_finite() && opts.duration_s > 0.0) {
            return Err(EvalError::Duration(opts.duration_s));
        }
        if !(opts.success_radius_m.is_finite() && opts.success_radius_m > 0.0) {
            return Err(EvalError::Radius(opts.success_radius_m));
        }
    }
    let mut rows = Vec::with_capacity(models);
    for (i, l) in loaded.into_iter().enumerate() {
        let label = opts
            .labels
            .get(i)
            .cloned()
            .unwrap_or_else(|| l.config.name.clone());
        let setup = model_setup(opts, l, i, label, &rig, lambda_depth)?;
        rows.push(match (&opts.dataset, &opts.world) {
            (Some(path), _) => offline_mode(&setup, path, opts.stride)?,
            (None, Some(w)) => world_loop::evaluate(&setup, w, i)?,
            (None, None) => {
                let options = closed_loop::ClosedLoopOptions {
                    duration_s: opts.duration_s,
                    camera_size: opts.camera_size,
                    expert_hz: opts.expert_hz,
                    success_radius_m: opts.success_radius_m,
                };
                closed_loop::evaluate(&setup, &options)?
            }
        });
    }
    let chart = match &opts.world {
        Some(w) => Some(world_loop::chart(&rows, w)?),
        None => None,
    };
    Ok(EvalTable { rows, chart })
}

/// The setup of model `i`: its weights, its plot directory (`plots`, or `plots/LABEL`
/// when several models share the table).
fn model_setup(
    opts: &EvalOptions,
    loaded: models::checkpoint::Loaded,
    i: usize,
    label: String,
    rig: &RigConfig,
    lambda_depth: f32,
) -> Result<EvalSetup, EvalError> {
    let cfg = if opts.world.as_ref().is_some_and(|w| w.f32) {
        loaded.config.in_f32()
    } else {
        loaded.config
    };
    let cameras = midmoe_rig::Rig::aloha_sim().cameras().len();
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
    let weights = loaded.weights;
    let weights_origin = match opts.weights.get(i) {
        Some(path) if loaded.provenance.policy_trained() => {
            runtime::launch::WeightsOrigin::Checkpoint(path.clone())
        }
        Some(path) => runtime::launch::WeightsOrigin::Untrained(path.clone()),
        None => runtime::launch::WeightsOrigin::Seeded,
    };
    let plots = opts.plots.as_ref().map(|dir| {
        if opts.models.len().max(opts.weights.len()) > 1 {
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
        sigma: opts.sigma as f32,
        realisations: opts.realisations,
        seed: opts.seed,
        horizon_stride: opts.horizon_stride,
        lambda_depth,
        plots,
        plot_frames: opts.plot_frames,
        backend: opts.backend,
        expert_hz: opts.expert_hz,
    })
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
