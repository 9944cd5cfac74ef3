//! midmoe's simulated ALOHA world: MuJoCo physics on gym-aloha's scenes behind the robot's
//! own interfaces — two Dynamixel Protocol 2.0 buses on pseudo-terminals (firmware_bridge's
//! simulator with MuJoCo's joints as the servo plant) and four rendered cameras served on a
//! Unix socket — with tasks judged by gym-aloha's reward code and scripted demonstrations.
//!
//! - [`physics`]: the Python child that runs MuJoCo and gym-aloha.
//! - [`plant`]: servos ⇄ joints; [`gripper`]: servo angle ⇄ normalised ⇄ finger, once.
//! - [`task`]: tasks, success rules, seeds; [`episode`]: the per-episode JSON record.
//! - [`scripted`]: inverse-kinematics demonstrations; [`server`]: the world process.
//! - `record` (feature `hdf5`): scripted demonstrations as ALOHA HDF5 episodes with the
//!   simulator's ground truth (camera poses, object poses and 2D boxes, gripper contacts),
//!   written through `midmoe_episode`, which holds the layout.
//! - [`wire`]: the one message framing (docs/world.md documents the protocols).

#![warn(missing_docs)]

pub mod cameras;
pub mod client;
pub mod episode;
pub mod gripper;
pub mod physics;
pub mod plant;
#[cfg(feature = "hdf5")]
pub mod record;
pub mod scripted;
pub mod server;
pub mod task;
pub mod wire;

use std::path::PathBuf;

/// Why the world could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// The physics child could not be started.
    #[error(
        "cannot start the physics child with {python}: {source} (set --python or MIDMOE_WORLD_PYTHON to a Python with mujoco 3.8.1, gym-aloha 0.1.5 and dm-control; scripts/world-venv.sh makes one)"
    )]
    SpawnPhysics {
        /// The interpreter tried.
        python: PathBuf,
        /// Why it failed.
        #[source]
        source: std::io::Error,
    },
    /// The physics child stopped answering.
    #[error("the physics child exited ({status}); its last words:\n{stderr}")]
    PhysicsDied {
        /// Its exit status, or why it is taken for dead.
        status: String,
        /// The end of its standard error.
        stderr: String,
    },
    /// The physics child refused a request.
    #[error("physics: {0}")]
    Physics(String),
    /// A message did not have the expected form.
    #[error("world protocol: {0}")]
    Protocol(String),
    /// The arm description does not fit the scene's arms.
    #[error("arm {arm}: {what}")]
    ArmMismatch {
        /// The arm description's name.
        arm: String,
        /// What does not fit.
        what: String,
    },
    /// The rig cannot be simulated (a camera without a scene camera, a task without a time
    /// limit).
    #[error("{0}")]
    Rig(String),
    /// A simulated bus could not be set up.
    #[error("world bus")]
    Bus(#[from] firmware_bridge::sim::SimError),
    /// The scripted demonstration found no joint solution.
    #[error("scripted {task}: {what}")]
    Scripted {
        /// The task.
        task: task::Task,
        /// What failed.
        what: String,
    },
    /// A file or socket operation failed.
    #[error("{what}")]
    File {
        /// What was being done, naming the path.
        what: String,
        /// Why it failed.
        #[source]
        source: std::io::Error,
    },
    /// Other I/O.
    #[error("world I/O")]
    Io(#[source] std::io::Error),
    /// Writing an HDF5 episode failed (what was being done, naming the path; the HDF5
    /// library's error as its cause).
    #[cfg(feature = "hdf5")]
    #[error(transparent)]
    Episode(#[from] midmoe_episode::WriteError),
}
