//! Robot and camera geometry for the seed's metrics: ViperX-300s forward kinematics,
//! the ALOHA bimanual rig, pinhole projection and the achieved trajectory τ.
//!
//! # Units and frames
//! - Lengths in **metres**, angles in **radians**, all in `f64` (nalgebra).
//! - **World frame**: origin at the centre of the table top, `z` up, `x` from the left arm's
//!   base towards the right arm's base, `y = z × x` (away from the front of the table, where
//!   `cam_low` stands).
//! - **Arm base frame**: the vx300s's own frame (policy.md's PoE description: `x` forward
//!   along the arm at zero joints, `z` up, origin on the table under the waist axis).
//! - **End-effector frame**: the PoE's `M` frame (interbotix `ee_gripper_link`: `x` along
//!   the gripper, `z` up at zero joints).
//! - **Camera frame**: OpenCV — looks along `+z`, `x` right, `y` down in the image.
//! - **Image coordinates** returned by projection are **normalised** to `[0, 1]`
//!   (`u = x_px / width`, `v = y_px / height`), as the seed's representations are, so the
//!   metrics' λ keep the seed's scale at any resolution. Points outside the image are valid
//!   (their `u`/`v` leave `[0, 1]`); points at or behind the camera are errors.
//!
//! # qpos layout
//! ALOHA's 14 values: `[left waist, shoulder, elbow, forearm_roll, wrist_angle,
//! wrist_rotate, left gripper, right × 6, right gripper]` (radians; grippers unused here).

mod camera;
mod fk;
mod recorded;
mod rig;
mod trace;

pub use camera::{ImagePoint, PinholeCamera};
pub use fk::{ArmSide, Bimanual, PoeArm, QPOS_LEN, ScrewAxis, exp_twist};
pub use recorded::{CameraModels, RecordedCamera, RecordedCameras};
pub use rig::{BasePose, CameraConfig, CameraMount, RigConfig};
pub use trace::{Horizon, TracePoint, achieved_trace};

/// Why a geometric quantity could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// A joint-position vector has the wrong length.
    #[error("qpos has {got} values, expected {want} (ALOHA layout)")]
    QposLength {
        /// Its length.
        got: usize,
        /// The ALOHA layout's length.
        want: usize,
    },
    /// An input holds a NaN or infinity.
    #[error("non-finite value in {what}")]
    NonFinite {
        /// Which input.
        what: &'static str,
    },
    /// A point does not project: it is at or behind the camera's image plane.
    #[error("point is at or behind camera {camera} (depth {depth} m along its optical axis)")]
    BehindCamera {
        /// The camera's name.
        camera: String,
        /// The point's depth along the optical axis, in metres.
        depth: f64,
    },
    /// An episode with no frames, or a horizon with no points.
    #[error("empty trajectory (an episode without frames or a horizon without points)")]
    EmptyTrajectory,
    /// A trace stride of 0 was asked for.
    #[error("trace stride must be at least 1 timestep")]
    ZeroStride,
    /// A frame index is past the episode's end.
    #[error("frame {t} is past the episode's end ({len} frames)")]
    FrameOutOfRange {
        /// The frame index asked for.
        t: usize,
        /// The episode's length, in frames.
        len: usize,
    },
    /// The rig has no camera of this name.
    #[error("unknown camera {0:?}")]
    UnknownCamera(String),
    /// The rig config is invalid; holds why.
    #[error("bad rig config: {0}")]
    BadConfig(String),
}

impl GeometryError {
    /// Whether this concerns one frame only — a point at or behind the camera, which other
    /// frames need not have — rather than the input as a whole (a malformed qpos, non-finite
    /// joints, an unknown camera). The metrics leave such a frame's arm out and go on.
    pub fn is_frame_local(&self) -> bool {
        matches!(self, Self::BehindCamera { .. })
    }
}
