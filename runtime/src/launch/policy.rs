//! The policy of a run: built with its int8 input ranges — from a calibration file, or
//! calibrated at start-up on frames from the run's own cameras — and placed on its backend
//! ([`models::policy::placement`]).

use kernels::gpu::BackendPref;
use models::calibration::CalibrationFile;
use models::config::ModelConfig;
use models::frame::{Frame, FrameSet, frame_views};
use models::policy::placement::{Placement, place_policy};
use models::policy::{Int8Ranges, Policy};
use models::tuning::KernelTuning;
use models::weights::WeightSet;

use super::{LaunchError, PlacedPolicy, WeightsOrigin};
use crate::observe::Camera;
use crate::system::RunLabels;

/// How many frame sets the start-up calibration takes, and how far apart (camera time).
const CALIBRATION_SETS: u64 = 4;
const CALIBRATION_SPACING_NS: u64 = 250_000_000;

/// Where the int8 plans' input ranges come from.
#[derive(Clone, Copy)]
pub enum Calibration<'a> {
    /// A file from `midmoe quantize --out`, made for this model and weights.
    File(&'a CalibrationFile),
    /// Frames from the run's cameras, a quarter second apart from `start_ns`.
    Cameras {
        /// Camera time of the first set.
        start_ns: u64,
    },
}

/// One frame from every camera at `time_ns` (camera time).
pub(super) fn capture_set(
    cameras: &mut [Box<dyn Camera>],
    time_ns: u64,
) -> Result<FrameSet, LaunchError> {
    cameras
        .iter_mut()
        .map(|c| {
            let mut buf = vec![0; c.frame_len()];
            c.capture(time_ns, &mut buf)
                .map_err(|source| LaunchError::Camera {
                    camera: c.name().to_owned(),
                    source,
                })?;
            Ok((buf, c.height(), c.width()))
        })
        .collect()
}

/// [`CALIBRATION_SETS`] frame sets from `cameras`.
fn calibration_frames(
    cameras: &mut [Box<dyn Camera>],
    start_ns: u64,
) -> Result<Vec<FrameSet>, LaunchError> {
    (0..CALIBRATION_SETS)
        .map(|k| capture_set(cameras, start_ns + k * CALIBRATION_SPACING_NS))
        .collect()
}

/// Builds the policy of `cfg` with weights `ws`, its convolutions' forms chosen by
/// `tuning`, and places it as `pref` says.
pub fn build_policy(
    cfg: &ModelConfig,
    ws: &WeightSet,
    calibration: Calibration<'_>,
    cameras: &mut [Box<dyn Camera>],
    seed: u64,
    pref: BackendPref,
    tuning: &KernelTuning,
) -> Result<(Policy, Placement), LaunchError> {
    let sets = match calibration {
        Calibration::File(_) => Vec::new(),
        Calibration::Cameras { start_ns } => calibration_frames(cameras, start_ns)?,
    };
    let views: Vec<Vec<Frame<'_>>> = sets.iter().map(|set| frame_views(set)).collect();
    let build = || {
        let ranges = match calibration {
            Calibration::File(file) => Int8Ranges::File(file),
            Calibration::Cameras { .. } => Int8Ranges::Frames(&views),
        };
        Policy::build(cfg, ws, ranges, seed, tuning)
    };
    place_policy(pref, build).map_err(LaunchError::Policy)
}

impl PlacedPolicy {
    /// A built and placed policy, ready for [`super::launch`].
    pub fn new(policy: Policy, placement: &Placement, weights: WeightsOrigin) -> Self {
        let labels = RunLabels {
            model: policy.config().name.clone(),
            backend: placement.backend.to_owned(),
        };
        Self {
            parts: policy.into_parts(),
            labels,
            weights,
        }
    }
}
