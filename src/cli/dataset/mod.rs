//! `midmoe relabel` and `midmoe weights`: offline passes over a directory of ALOHA-layout
//! HDF5 episodes (one `*.hdf5` / `*.h5` file per episode), one episode in memory at a time.
//!
//! Both need the root crate's `hdf5` feature (the system libhdf5); without it the commands
//! exist but say how to get them. Outputs go to one directory per episode, named after the
//! episode file's stem, written under a temporary name and renamed into place whole, so an
//! interrupted run never leaves a half-written episode behind. An episode that cannot be
//! read is reported on stderr and in `summary.json` and skipped; it is never dropped
//! silently.

mod args;
#[cfg(feature = "hdf5")]
mod episodes;
#[cfg(feature = "hdf5")]
mod experts;
#[cfg(feature = "hdf5")]
mod progress;
pub(crate) mod relabel;
pub(crate) mod weights;

use std::path::PathBuf;

pub(crate) use args::{RelabelArgs, WeightsArgs};

/// Everything `relabel` and `weights` can fail with as a whole (an unreadable episode is
/// not an error of the run: it is skipped and listed).
#[derive(Debug, thiserror::Error)]
// Without `hdf5` only `NeedsHdf5` is ever built.
#[cfg_attr(not(feature = "hdf5"), allow(dead_code))]
pub enum DatasetError {
    #[error(
        "midmoe {command} reads HDF5 episodes: rebuild with `cargo build --features hdf5` \
         (it links the system libhdf5, e.g. Debian's libhdf5-dev)"
    )]
    #[cfg_attr(feature = "hdf5", allow(dead_code))]
    NeedsHdf5 { command: &'static str },
    #[error("--dataset {}: not a directory", path.display())]
    NotADirectory { path: PathBuf },
    #[error("--dataset {}: no episode files (*.hdf5, *.h5) in it", path.display())]
    NoEpisodes { path: PathBuf },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Rig {
        path: PathBuf,
        #[source]
        source: models::geometry::GeometryError,
    },
    #[error("{0}")]
    Argument(String),
    #[error("model: {0}")]
    Model(#[source] models::config::ConfigError),
    #[error("weights: {0}")]
    Weights(String),
    #[error("{}: {source}", path.display())]
    Npy {
        path: PathBuf,
        #[source]
        source: models::npy::NpyError,
    },
    #[error("{}: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("plot: {0}")]
    Plot(#[source] midmoe_plot::PlotError),
    #[error("{0}")]
    Metric(#[source] models::metrics::MetricError),
    #[error("no episode could be processed ({skipped} skipped: see the messages above)")]
    AllSkipped { skipped: usize },
}
