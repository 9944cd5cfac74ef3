//! midmoe's recorded episodes, in one place: the HDF5 layout (ALOHA's, plus the simulator's
//! ground truth under `/world`), the reader every consumer uses and the writer the world's
//! scripted demonstrations use. The layout's names and conventions are always here; the
//! reader and writer need the cargo feature `hdf5` (the system libhdf5).
//!
//! Layout (T time steps, H×W frames):
//!
//! ```text
//! /observations/qpos                     f64 [T, 14]  left 6 joints, gripper, right 6, gripper
//!                                                     (read: float32 or float64 [T, D])
//! /observations/qvel                     f64 [T, 14]  grippers as gym-aloha normalises them
//! /action                                f64 [T, 14]  grippers normalised (0 closed … 1 open)
//! /observations/images/<cam>             u8  [T, H, W, 3]  gzip, one frame per chunk
//! /world/cameras/<cam>/position          f64 [T, 3]   cam_xpos, m
//! /world/cameras/<cam>/xmat              f64 [T, 9]   cam_xmat, row-major, axes as columns
//! /world/cameras/<cam>/intrinsics        f64 [3, 3]   attribute fovy_deg
//! /world/cameras/<cam>/world_from_camera f64 [T, 7]   the OpenCV camera (x right, y down,
//!                                                     looking along +z): position, quaternion wxyz
//! /world/arm_bases                       f64 [2, 7]   left, right: position, quaternion wxyz
//! /world/objects/<body>                  f64 [T, 7]   position, quaternion wxyz
//! /world/boxes/<cam>                     f64 [T, 4]   u_min, v_min, u_max, v_max (NaN: unseen);
//!                                                     group attribute `object`
//! /world/contacts                        u8  [T, 2]   left, right finger touches an object
//! ```
//!
//! Root attributes of a recorded demonstration: `task`, `seed`, `sim`, `truncated`,
//! `demo_steps`, `control_period_s`, `mujoco`, `gym_aloha`, `assets_sha256`,
//! [`CAMERA_CONVENTION`] and [`TIME_CONVENTION`].
//!
//! `<cam>` are the rig's camera names (ALOHA's, in the policy's order: [`camera_names`]). A
//! real robot's episode has the ALOHA part only; [`Episode`](read::Episode) reads that part
//! (`/observations/qvel` and `/observations/effort` may be there and are ignored) and refuses
//! ALOHA's `compress=True` episodes (JPEG frames stored 1-D per time step, root attribute
//! `compress`); [`read::world_cameras`] reads the camera models under `/world` where a
//! simulator wrote them.
//!
//! Time convention, ALOHA's (ACT's `record_sim_episodes`): at index t the observations —
//! qpos, qvel, images and everything under `/world` but `arm_bases` — are the state *before*
//! action t, action t is the command sent after observing it (held for one 50 Hz step), and
//! the state it leads to is observation t + 1. Observation 0 is the state after the reset;
//! the state after the last action is not stored.

#![warn(missing_docs)]

#[cfg(feature = "hdf5")]
mod frame_reader;
#[cfg(feature = "hdf5")]
pub mod read;
#[cfg(feature = "hdf5")]
pub mod write;

#[cfg(feature = "hdf5")]
pub use read::{Episode, ReplayError, WorldCamera, WorldCameras, world_cameras};
#[cfg(feature = "hdf5")]
pub use write::{Attributes, CameraSeries, EpisodeWriter, WorldSeries, WriteError};

/// The cameras an ALOHA episode holds, in the order the policy takes them: the `aloha-sim`
/// rig's (the bench's are the same names in the same order; midmoe-rig's tests check it).
pub fn camera_names() -> Vec<&'static str> {
    midmoe_rig::Rig::aloha_sim().camera_names()
}

/// ALOHA records at 50 Hz: one time step, ns.
pub const FRAME_PERIOD_NS: u64 = 20_000_000;

/// Joint positions, `[T, D]`.
pub const QPOS: &str = "observations/qpos";
/// Joint velocities, `[T, D]`.
pub const QVEL: &str = "observations/qvel";
/// The commanded actions, `[T, D]`.
pub const ACTION: &str = "action";

/// The image dataset of camera `name`, `[T, H, W, 3]`.
pub fn image_dataset(name: &str) -> String {
    format!("observations/images/{name}")
}

/// The group of camera `name`'s recorded models under `/world`.
pub fn world_camera(name: &str) -> String {
    format!("world/cameras/{name}")
}

/// The arm bases, `[2, 7]`.
pub const ARM_BASES: &str = "world/arm_bases";

/// gzip level of the image chunks (h5py's default for `compression="gzip"`).
pub const GZIP_LEVEL: u8 = 4;

/// The root attribute `camera_convention`.
pub const CAMERA_CONVENTION: &str = "MuJoCo cameras. /world/cameras/<cam>/position is \
cam_xpos (m); xmat is cam_xmat, row-major, whose columns are the camera's x (right), y (up) \
and z axes in world coordinates: the camera looks along -z. A world point p is at \
c = xmat^T (p - position) in the camera frame. Pixels: u right, v down, row 0 at the top, \
integer coordinates at pixel centres (the image spans -0.5..W-0.5 by -0.5..H-0.5); \
u = cx + f c.x / (-c.z), v = cy - f c.y / (-c.z) with f = (H/2) / tan(fovy/2), \
cx = (W-1)/2, cy = (H-1)/2 (dm_control's Camera.matrix); intrinsics is that K for the frame \
(c.x, -c.y, -c.z). Boxes are the projections of the objects' corners, cut at 1 mm in front \
of the camera and clipped to the image; NaN when nothing of the object is in front of the \
camera or its box misses the image.";

/// The root attribute `time_convention`.
pub const TIME_CONVENTION: &str = "Index t: observations (qpos, qvel, images, /world \
cameras, objects, boxes, contacts) are the state before action t; action t is the command \
sent after observing it and held for one 50 Hz control step (10 physics steps of 2 ms); the \
state it leads to is observation t+1. Observation 0 is the reset state; the state after the \
last action is not stored (ACT's record_sim_episodes).";
