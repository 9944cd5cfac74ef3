//! `midmoe weights`: the seed's self-consistency weights for weighted imitation learning,
//! `w(s, a) = exp(−(1/|E|) Σ_E λ_E · Adherence(E(s), τ))` per frame, and each expert's
//! adherence, for every frame of every episode of a dataset.
//!
//! ```text
//! OUT/<episode>/adherence.npy  float32 [T, n_experts]  (columns: OUT/experts.json)
//! OUT/<episode>/weights.npy    float32 [T]             in (0, 1]
//! OUT/<episode>/episode.json   the inputs' fingerprint and per-expert statistics
//! OUT/experts.json             one entry per column: expert, kind, camera, λ
//! OUT/summary.json             episodes, frames, skipped episodes and why, SS per expert,
//!                              weight statistics, λ used, frames per second
//! OUT/weights_hist.png         histogram of every frame's weight
//! ```
//!
//! Load in a trainer with `np.load("OUT/episode_0/weights.npy")`.
//!
//! # What is measured
//! - Each expert runs on its camera's frame at `t` (f32; see `experts`); its head is
//!   decoded in normalised image coordinates.
//! - τ is the achieved trajectory from the recorded qpos over the next `--horizon` steps
//!   ([`models::geometry::achieved_trace`], 10 points, clamped at the episode's end) in the
//!   expert's camera, for **both arms**; an expert's adherence is the **minimum over the two
//!   arms** ([`models::metrics::bimanual`], which also holds the one rule for unmeasurable
//!   frames; [`models::metrics::measure_episode`] runs it over an episode).
//! - Kinds the seed defines no adherence for (bbox3d, keypoints, language) get a NaN column
//!   and take no part in the weight (`measured: false` in experts.json). A frame where an
//!   expert is unmeasurable (no arm's adherence defined: a grasp point behind the camera, a
//!   head that does not decode) is NaN in its column, counted in summary.json, and the
//!   weight is taken over the experts that are defined there; a frame with none is NaN.
//! - The weight is positive: the appendix prints a leading minus, but Algorithm 1 and its
//!   reward-weighted-regression derivation weight samples by exp(R) > 0 (policy.md).
//!
//! # Passes, streaming and resuming
//! Pass 1 runs the experts, one episode in memory at a time (its qpos and one frame per
//! camera), and commits `OUT/<episode>/` whole (temporary directory, then rename) with an
//! `episode.json` holding the inputs' fingerprint: model config, weights file (size and
//! mtime), rig, horizon, backend and the episode file's size and mtime. A rerun skips every
//! episode whose fingerprint matches, so an interrupted run resumes where it stopped and
//! produces the same files. Pass 2 turns adherence into weights; it needs λ, which for
//! `--lambda scale` is 1 / (dataset max of each expert's adherence), known only after pass
//! 1 (from the per-episode maxima in episode.json). It is cheap and always rerun, so a
//! different `--lambda` reuses pass 1. One run per `OUT` at a time.
//!
//! Memory: the experts, one episode's qpos and actions (what `midmoe_episode::Episode`
//! holds), one frame per camera, the episode's `[T, n_experts]` adherence, and 8 bytes per
//! frame of the whole dataset (every weight, for the histogram and the quantiles).

use std::path::PathBuf;

use kernels::gpu::BackendPref;

use crate::{DatasetError, Progress};

#[cfg(feature = "hdf5")]
mod episode;
#[cfg(feature = "hdf5")]
mod run;

/// The λ_E of the self-consistency weight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lambda {
    /// The seed's table: bbox 4.0, grasp 1.0, trace 2D 2.0, trace depth 2.0.
    Paper,
    /// Every λ_E = 1.
    Uniform,
    /// λ_E = 1 / (max adherence of expert E over the dataset): two passes.
    Scale,
}

impl Lambda {
    /// The name `summary.json` and the histogram's title give it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Uniform => "uniform",
            Self::Scale => "scale",
        }
    }
}

/// What `weights` reads, how it measures, and where it writes.
#[derive(Debug, Clone)]
pub struct WeightsOptions {
    /// Directory of ALOHA-layout HDF5 episodes (*.hdf5, *.h5).
    pub dataset: PathBuf,
    /// Built-in model (tiny, compact, paper, sim) or a config TOML.
    pub model: String,
    /// A safetensors checkpoint holding the experts (`experts.{j}.*`); `None`: the
    /// deterministic seeded weights.
    pub weights: Option<PathBuf>,
    /// int8 input ranges (`midmoe quantize --out FILE`): the experts the config marks int8
    /// then run in int8; `None`: every expert in f32.
    pub calibration: Option<PathBuf>,
    /// λ_E per expert.
    pub lambda: Lambda,
    /// Timesteps the achieved trajectory τ spans: a positive multiple of the experts' 10
    /// trace points.
    pub horizon: usize,
    /// Rig TOML (arm bases, cameras); `None`: the built-in ALOHA layout.
    pub rig: Option<PathBuf>,
    /// Where the experts run.
    pub backend: BackendPref,
    /// Bins of the weights histogram (at least 1).
    pub bins: usize,
    /// Where to write: one directory per episode, summary.json, weights_hist.png.
    pub out: PathBuf,
    /// The tests' interruption point: after computing this many episodes, stop half-way
    /// through the next one, leaving the outputs as a kill would (see
    /// [`WeightsOutcome::Stopped`]). `None`: run to the end.
    pub stop_after_episodes: Option<usize>,
}

/// How a `weights` run ended (its failures are the `Err` of [`weights`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightsOutcome {
    /// Every episode was computed, reused or skipped, and the dataset's files are written.
    Finished,
    /// [`WeightsOptions::stop_after_episodes`] stopped the run half-way through an episode;
    /// that episode and the dataset's files are not written.
    Stopped {
        /// The episode's stem.
        episode: String,
        /// The frame it stopped before.
        frame: usize,
    },
}

/// Runs the experts over every episode of `options.dataset` and writes their adherence
/// and the weights into `options.out` (see the module), reporting to `progress`. Fails
/// with [`DatasetError::AllSkipped`] (after writing `summary.json`) when no episode could
/// be read.
pub fn weights(
    options: &WeightsOptions,
    progress: &mut dyn Progress,
) -> Result<WeightsOutcome, DatasetError> {
    imp(options, progress)
}

#[cfg(not(feature = "hdf5"))]
fn imp(_: &WeightsOptions, _: &mut dyn Progress) -> Result<WeightsOutcome, DatasetError> {
    Err(DatasetError::NeedsHdf5 { command: "weights" })
}

#[cfg(feature = "hdf5")]
fn imp(
    options: &WeightsOptions,
    progress: &mut dyn Progress,
) -> Result<WeightsOutcome, DatasetError> {
    run::run(options, progress)
}
