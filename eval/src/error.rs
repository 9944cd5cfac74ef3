//! Why an evaluation could not run: one error type for every mode, its messages naming the
//! `midmoe eval` flags.

use std::path::PathBuf;

use models::geometry::GeometryError;
use models::metrics::MetricError;
use models::policy::PolicyError;
use models::policy::placement::PlacementError;

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// σ is negative or not finite.
    #[error("--sigma must be a finite number ≥ 0, got {0}")]
    Sigma(f64),
    /// No noise realisation asked for (outside the world).
    #[error("--realisations must be at least 1 (0 only with --world: no perturbed episodes)")]
    NoRealisations,
    /// A count (named by its flag) that must be at least 1 is 0.
    #[error("--{0} must be at least 1")]
    ZeroCount(&'static str),
    /// The closed-loop run length is not a positive number of seconds.
    #[error("--duration must be a positive number of seconds, got {0}")]
    Duration(f64),
    /// The success radius is not a positive number of metres.
    #[error("--success-radius must be a positive number of metres, got {0}")]
    Radius(f64),
    /// λ is negative or not finite.
    #[error("--lambda-depth must be finite and ≥ 0, got {0}")]
    LambdaDepth(f32),
    /// The dataset is missing or holds no usable episode.
    #[error("--dataset {path}: {why}")]
    Dataset {
        /// The dataset given.
        path: PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// The rig file cannot be read or parsed.
    #[error("--rig {path}: {why}")]
    Rig {
        /// The rig file given.
        path: PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// An expert looks at a camera the rig does not have.
    #[error(
        "the model's expert {expert} looks at camera {camera}; the rig names cameras 0..{cameras}"
    )]
    ExpertCamera {
        /// The expert's index.
        expert: usize,
        /// The camera it looks at.
        camera: usize,
        /// How many cameras the rig names.
        cameras: usize,
    },
    /// The model, its weights or its inputs do not fit.
    #[error("{0}")]
    Model(String),
    /// The policy could not be placed on the backend.
    #[error("policy")]
    Placement(#[from] PlacementError<PolicyError>),
    /// A per-model option is given neither zero times nor once per model.
    #[error("--{what}: {got} given for {models} --model(s); give none or one per model")]
    PerModel {
        /// The option, by its flag.
        what: &'static str,
        /// How many were given.
        got: usize,
        /// How many models there are.
        models: usize,
    },
    /// Projecting τ into a camera failed.
    #[error("geometry")]
    Geometry(#[from] GeometryError),
    /// A metric (P, RI) could not be computed.
    #[error("metric")]
    Metric(#[from] MetricError),
    /// A recorded episode could not be read.
    #[error("episode {path}: {why}")]
    Episode {
        /// The episode file.
        path: PathBuf,
        /// What went wrong.
        why: String,
    },
    /// Closed-loop run `run` (0: unperturbed, j: realisation j) failed.
    #[error("run {run}")]
    Run {
        /// Which run.
        run: usize,
        /// Why it failed.
        #[source]
        source: Box<EvalError>,
    },
    /// The runtime could not be launched.
    #[error(transparent)]
    Launch(#[from] runtime::launch::LaunchError),
    /// A closed-loop run was interrupted.
    #[error("interrupted (Ctrl-C)")]
    Interrupted,
    /// A closed-loop run returned no record to score.
    #[error("the run returned no record")]
    NoRecord,
    /// An output (`--json`, `--plots`, a plot) could not be written.
    #[error("{what} {path}: {why}")]
    Output {
        /// Which output, by its flag.
        what: &'static str,
        /// Where it was to go.
        path: PathBuf,
        /// What went wrong.
        why: String,
    },
    /// The simulated world failed in the episode of this seed.
    #[error("world, episode seed {0}")]
    World(u64, #[source] Box<midmoe_world::WorldError>),
    /// The run of the episode of this seed could not start (cameras, kernel choices).
    #[error("episode seed {0}")]
    Session(u64, #[source] Box<runtime::session::SessionError>),
    /// Offline evaluation was asked of a build without the `hdf5` feature.
    #[error(
        "--dataset: this midmoe was built without HDF5 support (build with --features hdf5; needs libhdf5-dev)"
    )]
    NoHdf5,
}
