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
//! Memory: the experts, one episode's qpos and actions (what `runtime`'s `Episode` holds),
//! one frame per camera, the episode's `[T, n_experts]` adherence, and 8 bytes per frame of
//! the whole dataset (every weight, for the histogram and the quantiles).

use super::{DatasetError, WeightsArgs};
use crate::cli::CliError;

#[cfg(feature = "hdf5")]
mod episode;
#[cfg(feature = "hdf5")]
mod run;

/// Runs `midmoe weights`.
pub fn run(args: WeightsArgs) -> Result<(), CliError> {
    imp(&args).map_err(CliError::Dataset)
}

#[cfg(not(feature = "hdf5"))]
fn imp(_: &WeightsArgs) -> Result<(), DatasetError> {
    Err(DatasetError::NeedsHdf5 { command: "weights" })
}

#[cfg(feature = "hdf5")]
fn imp(args: &WeightsArgs) -> Result<(), DatasetError> {
    run::run(args)
}

/// The test hook: `MIDMOE_TEST_STOP_AFTER_EPISODES=n` makes the process exit (status 75,
/// no cleanup, as a kill would) half-way through the episode after the `n`-th one it
/// computed, so tests can interrupt a run at a known point. The measuring pass stops when
/// this command's per-frame callback says so; the exit is this command's.
#[cfg_attr(not(feature = "hdf5"), allow(dead_code))]
pub const STOP_AFTER_ENV: &str = "MIDMOE_TEST_STOP_AFTER_EPISODES";
