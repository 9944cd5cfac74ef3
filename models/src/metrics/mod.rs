//! The seed's measurements (appendix "Sensitivity metrics" and "Self-consistency weights",
//! restated in policy.md "Metrics"): per-representation adherence, the Sensitivity Score,
//! the Robustness Index and the self-consistency weights for weighted imitation learning;
//! on the bimanual rig ([`bimanual`]: both arms, one rule for unmeasurable frames, the
//! per-expert tally) and over a recorded episode ([`episode`]).
//!
//! # Units
//! - Image positions are **normalised** `[0, 1]` coordinates (`u = x_px / width`,
//!   `v = y_px / height`), as the seed defines its representations; decode an expert's head
//!   with [`decode_normalised`] to get them. An adherence of 0.1 is
//!   a tenth of the image, whatever its resolution, so the seed's λ keep their scale.
//! - Depths in **metres** along the camera's optical axis; angles in **radians**.
//! - τ ([`crate::geometry::TracePoint`]) comes from [`crate::geometry::achieved_trace`]:
//!   normalised uv, depth, and the end effector's orientation in the camera frame.
//!
//! # Choices the seed leaves open (documented at each item)
//! - Trace depth: `(1/k) Σ (‖p_E − p_τ‖ + λ_d |d_E − d_τ|)` (policy.md's reading of the
//!   appendix's formula), with λ_d = [`SEED_LAMBDA_DEPTH`].
//! - Trace pose-aware (no formula in the seed): trace 2D + 0.1 × the mean quaternion distance,
//!   the grasp plan's 0.1 orientation weight.
//! - The grasp plan's centroid and offset are camera-frame metres (the expert's camera);
//!   see [`grasp_adherence`].
//! - Weights are positive: see [`self_consistency_weight`].
//!
//! # Example: one frame's weight
//! ```
//! use models::config::RepresentationKind;
//! use models::geometry::{achieved_trace, ArmSide, Horizon, RigConfig};
//! use models::metrics::{adherence, self_consistency_weight, Lambdas, SEED_LAMBDA_DEPTH};
//! use models::representation::Representation;
//!
//! let rig = RigConfig::aloha();
//! let episode = vec![vec![0.0f32; 14]; 120]; // qpos per frame
//! let mut tau = Vec::new();
//! achieved_trace(&rig, "cam_high", ArmSide::Left, |k| &episode[k], episode.len(), 0,
//!                Horizon::SEED, &mut tau)?;
//! // An expert's raw head, decoded in normalised coordinates (width = height = 1).
//! let trace = Representation::decode(RepresentationKind::Trace2d, &[0.0; 20], 1.0, 1.0)?;
//! let camera = rig.camera("cam_high", &episode[0])?;
//! let a = adherence(&trace, &camera, &tau, SEED_LAMBDA_DEPTH)?.expect("trace2d has one");
//! let w = self_consistency_weight(&[(RepresentationKind::Trace2d, a)], &Lambdas::paper())?;
//! assert!(w > 0.0 && w <= 1.0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! All arithmetic is in `f32` (glam) except the accumulators of the Sensitivity Score, the
//! Robustness Index and the performance measures, which are `f64`.

mod adherence;
pub mod bimanual;
pub mod episode;
mod sensitivity;
mod weights;

use crate::config::RepresentationKind;
use crate::geometry::GeometryError;

pub use adherence::{
    GRASP_ORIENTATION_WEIGHT, SEED_LAMBDA_DEPTH, adherence, bbox2d_adherence, grasp_adherence,
    quat_distance, trace_depth_adherence, trace_pose_adherence, trace2d_adherence,
};
pub use bimanual::{
    AdherenceTally, ArmTraces, ArmUnmeasurable, Unmeasurable, bimanual_adherence,
    decode_normalised, defines_adherence,
};
pub use episode::{
    EpisodeAdherence, EpisodeError, EpisodeMeasure, EpisodePass, FrameExperts, episode_weights,
    measure_episode,
};
pub use sensitivity::{
    ActionErrorPerformance, Performance, SUCCESS_FLOOR, SensitivityScore, TaskSuccessPerformance,
    robustness_index,
};
pub use weights::{LambdaChoice, Lambdas, self_consistency_weight};

/// Why a metric could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricError {
    /// τ has no points.
    #[error("empty achieved trajectory")]
    EmptyTrajectory,
    /// A trace's points and τ's must correspond one to one.
    #[error("expert trace has {expert} points, achieved trajectory {achieved}")]
    LengthMismatch {
        /// The expert trace's points.
        expert: usize,
        /// The achieved trajectory's points.
        achieved: usize,
    },
    /// An input holds a NaN or infinity.
    #[error("non-finite value in {what}")]
    NonFinite {
        /// Which input.
        what: &'static str,
    },
    /// A quantity that must not be negative is.
    #[error("negative {what}: {value}")]
    Negative {
        /// Which quantity.
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// No adherence is defined for this kind (where one is required).
    #[error("no adherence is defined for {0:?}")]
    Unsupported(RepresentationKind),
    /// The Robustness Index divides by P_0, which must be positive and finite.
    #[error("baseline performance must be positive and finite, got {0}")]
    NonPositiveBaseline(f64),
    /// λ_E ∝ 1 / max adherence needs a positive, finite maximum.
    #[error("scale λ for {kind:?}: max adherence {max} must be positive and finite")]
    NonPositiveMax {
        /// The representation kind.
        kind: RepresentationKind,
        /// Its max adherence.
        max: f32,
    },
    /// A mean over nothing.
    #[error("no samples")]
    NoSamples,
    /// Predicted and recorded actions differ in length.
    #[error("predicted action has {predicted} values, recorded {recorded}")]
    ActionLength {
        /// The predicted action's length.
        predicted: usize,
        /// The recorded action's length.
        recorded: usize,
    },
    /// Projecting a representation's 3-D point failed.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
}
