//! The command-line arguments of `relabel` and `weights` (compiled with or without the
//! `hdf5` feature, so `--help` works everywhere).

use std::path::PathBuf;

use clap::{Args, ValueEnum};

#[derive(Debug, Clone, Args)]
pub struct RelabelArgs {
    /// Directory of ALOHA-layout HDF5 episodes (*.hdf5, *.h5).
    #[arg(long, value_name = "DIR")]
    pub dataset: PathBuf,
    /// Where to write the labels: one directory per episode.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Rig TOML (arm bases, cameras); default: the built-in ALOHA layout at 640×480
    /// (the aloha-bench rig's, rig/aloha-bench.toml).
    #[arg(long, value_name = "FILE")]
    pub rig: Option<PathBuf>,
    /// Points per trace.
    #[arg(long, default_value_t = 10)]
    pub horizon_points: usize,
    /// Timesteps between trace points.
    #[arg(long, default_value_t = 10)]
    pub horizon_stride: usize,
}

/// The λ_E of the self-consistency weight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LambdaArg {
    /// The seed's table: bbox 4.0, grasp 1.0, trace 2D 2.0, trace depth 2.0.
    Paper,
    /// Every λ_E = 1.
    Uniform,
    /// λ_E = 1 / (max adherence of expert E over the dataset): two passes.
    Scale,
}

impl From<LambdaArg> for midmoe_dataset::Lambda {
    fn from(arg: LambdaArg) -> Self {
        match arg {
            LambdaArg::Paper => Self::Paper,
            LambdaArg::Uniform => Self::Uniform,
            LambdaArg::Scale => Self::Scale,
        }
    }
}

/// Where the experts run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum WeightsBackend {
    /// The CPU kernels.
    Cpu,
    /// wgpu on a real GPU (discrete or integrated), the CPU otherwise.
    Auto,
    /// wgpu on any adapter, CPU adapters (lavapipe) included.
    Wgpu,
}

impl From<WeightsBackend> for kernels::gpu::BackendPref {
    fn from(arg: WeightsBackend) -> Self {
        match arg {
            WeightsBackend::Cpu => Self::Cpu,
            WeightsBackend::Auto => Self::Auto,
            WeightsBackend::Wgpu => Self::Wgpu,
        }
    }
}

#[derive(Debug, Clone, Args)]
pub struct WeightsArgs {
    /// Directory of ALOHA-layout HDF5 episodes (*.hdf5, *.h5).
    #[arg(long, value_name = "DIR")]
    pub dataset: PathBuf,
    /// Built-in model (tiny, compact, paper, sim) or a config TOML.
    #[arg(long, default_value = "compact")]
    pub model: String,
    /// A safetensors checkpoint holding the experts (`experts.{j}.*`); default: the
    /// deterministic seeded weights.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// int8 input ranges from `midmoe quantize --out FILE`, made for this model and these
    /// weights: the experts the config marks int8 then run in int8, as `midmoe run` runs
    /// them (default: every expert in f32).
    #[arg(long, value_name = "FILE")]
    pub calibration: Option<PathBuf>,
    /// λ_E per expert.
    #[arg(long = "lambda", value_enum, default_value_t = LambdaArg::Paper)]
    pub lambda: LambdaArg,
    /// Timesteps the achieved trajectory τ spans: the experts' 10 trace points, one every
    /// K/10 steps (default 100: the seed's 10 points, one every 10 timesteps).
    #[arg(long, default_value_t = 100)]
    pub horizon: usize,
    /// Rig TOML (arm bases, cameras); default: the built-in ALOHA layout.
    #[arg(long, value_name = "FILE")]
    pub rig: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = WeightsBackend::Cpu)]
    pub backend: WeightsBackend,
    /// Bins of the weights histogram.
    #[arg(long, default_value_t = 40)]
    pub bins: usize,
    /// Where to write: one directory per episode, summary.json, weights_hist.png.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}
