//! The record each episode ends with (JSON): enough to replay it in another simulator and
//! judge it again.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::WorldError;
use crate::physics::Versions;
use crate::task::Task;

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    /// The task's success reward was reached.
    Success,
    /// The time limit passed first.
    TimeLimit,
    /// A client (the runtime's safety layer) stopped it.
    SafetyStop,
    /// The world was stopped mid-episode.
    Stopped,
}

/// One episode, as the world saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Format tag.
    pub format: String,
    /// The task.
    pub task: Task,
    /// The seed its objects were sampled from.
    pub seed: u64,
    /// mujoco, gym-aloha and the assets' hash.
    pub versions: Versions,
    /// The objects' poses at the start (position, quaternion w x y z).
    pub initial_objects: BTreeMap<String, [f64; 7]>,
    /// Whether the task succeeded.
    pub success: bool,
    /// The highest reward reached.
    pub max_reward: u32,
    /// The reward that counts as success.
    pub success_reward: u32,
    /// How it ended.
    pub end: EpisodeEnd,
    /// The control period the trajectories are sampled at, s.
    pub dt: f64,
    /// Per tick, what the buses commanded: gym-aloha's 14-D joint vector, grippers
    /// normalised (a joint whose servo is off repeats its measured value).
    pub commanded: Vec<[f64; 14]>,
    /// Per tick, the measured joints after the tick, the same layout.
    pub measured: Vec<[f64; 14]>,
    /// Per tick, the reward after it.
    pub reward: Vec<u32>,
}

/// The format tag of [`EpisodeRecord`].
pub const EPISODE_FORMAT: &str = "midmoe-world-episode/1";

impl EpisodeRecord {
    /// FNV-1a over the bits of the commanded, then the measured trajectory.
    pub fn trajectory_digest(&self) -> u64 {
        self.commanded
            .iter()
            .chain(&self.measured)
            .fold(models::weights::Fnv1a64::new(), |h, row| h.write_f64s(row))
            .finish()
    }

    /// Writes the record to `dir/<task>_seed<seed>.json` through a temporary file, so a
    /// reader never sees half a record. Returns the path.
    pub fn write_into(&self, dir: &Path) -> Result<PathBuf, WorldError> {
        let path = dir.join(format!("{}_seed{}.json", self.task, self.seed));
        let partial = path.with_extension("json.partial");
        let text =
            serde_json::to_vec_pretty(self).map_err(|e| WorldError::Protocol(e.to_string()))?;
        let file_err = |what: &str, source| WorldError::File {
            what: format!("{what} {}", partial.display()),
            source,
        };
        std::fs::write(&partial, text).map_err(|e| file_err("cannot write", e))?;
        std::fs::rename(&partial, &path).map_err(|e| {
            let _ = std::fs::remove_file(&partial);
            file_err("cannot rename", e)
        })?;
        Ok(path)
    }
}
