#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

pub mod episodes;
pub mod experts;
pub mod relabel;
pub mod weights;

use std::path::PathBuf;

pub use relabel::{RelabelOptions, relabel};
pub use weights::{Lambda, WeightsOptions, WeightsOutcome, weights};

/// Where a pass reports what it is doing: one episode at a time, and messages for the user.
/// The caller draws it (a progress bar, log lines) or ignores it.
pub trait Progress {
    /// Episode `index` of `total` (named `name`) starts; it is `steps` units of work long.
    fn start(&mut self, index: usize, total: usize, name: &str, steps: usize);
    /// `done` units of the current episode's work are done.
    fn set_step(&mut self, done: usize);
    /// A message for the user (the current episode goes on).
    fn note(&mut self, line: &str);
    /// The current episode ended (if one was started); `line` says how.
    fn done(&mut self, line: &str);
}

/// A [`Progress`] that reports nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&mut self, _: usize, _: usize, _: &str, _: usize) {}
    fn set_step(&mut self, _: usize) {}
    fn note(&mut self, _: &str) {}
    fn done(&mut self, _: &str) {}
}

/// Everything `relabel` and `weights` can fail with as a whole (an unreadable episode is
/// not an error of the run: it is skipped and listed).
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The crate was built without the `hdf5` feature, so episodes cannot be read.
    #[error(
        "midmoe {command} reads HDF5 episodes: rebuild with `cargo build --features hdf5` \
         (it links the system libhdf5, e.g. Debian's libhdf5-dev)"
    )]
    NeedsHdf5 {
        /// The command that was asked for (`relabel`, `weights`).
        command: &'static str,
    },
    /// The dataset path is not a directory.
    #[error("--dataset {}: not a directory", path.display())]
    NotADirectory {
        /// The dataset path.
        path: PathBuf,
    },
    /// The dataset directory holds no episode file.
    #[error("--dataset {}: no episode files (*.hdf5, *.h5) in it", path.display())]
    NoEpisodes {
        /// The dataset directory.
        path: PathBuf,
    },
    /// Reading or writing a file or directory failed.
    #[error("{}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What failed.
        #[source]
        source: std::io::Error,
    },
    /// The rig TOML does not parse or describes no valid rig.
    #[error("{}", path.display())]
    Rig {
        /// The rig file.
        path: PathBuf,
        /// What is wrong with it.
        #[source]
        source: models::geometry::GeometryError,
    },
    /// An option or an input is out of range; the message says which and why.
    #[error("{0}")]
    Argument(String),
    /// The model config cannot be loaded.
    #[error("model")]
    Model(#[source] models::config::ConfigError),
    /// The experts' weights, calibration or execution failed; the message says how.
    #[error("weights: {0}")]
    Weights(String),
    /// An .npy file cannot be read or written.
    #[error("{}", path.display())]
    Npy {
        /// The .npy file.
        path: PathBuf,
        /// What failed.
        #[source]
        source: models::npy::NpyError,
    },
    /// A JSON file cannot be parsed or encoded.
    #[error("{}", path.display())]
    Json {
        /// The JSON file.
        path: PathBuf,
        /// What failed.
        #[source]
        source: serde_json::Error,
    },
    /// The weights histogram cannot be drawn.
    #[error("plot")]
    Plot(#[source] midmoe_plot::PlotError),
    /// λ or the weights cannot be computed from the adherence.
    #[error(transparent)]
    Metric(models::metrics::MetricError),
    /// Every episode was skipped.
    #[error("no episode could be processed ({skipped} skipped: see the messages above)")]
    AllSkipped {
        /// How many episodes were skipped.
        skipped: usize,
    },
}
