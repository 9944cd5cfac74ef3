//! Where a pass takes its cameras and arm bases from: the hand-edited rig, or the models a
//! simulator recorded with the episode (exact, per frame — `midmoe demos` writes them).

use super::{Bimanual, GeometryError, PinholeCamera, RigConfig};

/// One camera's model at every frame of an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedCamera {
    /// Its name (`cam_high`, …).
    pub name: String,
    /// Frame `t`'s intrinsics and pose.
    pub frames: Vec<PinholeCamera>,
}

/// Camera models and arm bases recorded with an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedCameras {
    /// The arms' kinematics on the recorded bases.
    pub arms: Bimanual,
    /// Every recorded camera.
    pub cameras: Vec<RecordedCamera>,
}

/// Cameras and arm bases for τ and the metrics.
#[derive(Debug, Clone, Copy)]
pub enum CameraModels<'a> {
    /// The rig: world cameras fixed, wrist cameras on the end effector through FK.
    Rig(&'a RigConfig),
    /// An episode's recorded models.
    Recorded(&'a RecordedCameras),
}

impl<'a> From<&'a RigConfig> for CameraModels<'a> {
    fn from(rig: &'a RigConfig) -> Self {
        Self::Rig(rig)
    }
}

impl<'a> From<&'a RecordedCameras> for CameraModels<'a> {
    fn from(recorded: &'a RecordedCameras) -> Self {
        Self::Recorded(recorded)
    }
}

impl CameraModels<'_> {
    /// The arms on their bases.
    pub fn arms(&self) -> Bimanual {
        match self {
            Self::Rig(rig) => rig.bimanual(),
            Self::Recorded(r) => r.arms.clone(),
        }
    }

    /// Camera `name` at frame `t`, where the arms are at `qpos` (the rig's wrist cameras
    /// follow it; recorded cameras were recorded at `t`).
    pub fn camera(
        &self,
        name: &str,
        t: usize,
        qpos: &[f32],
    ) -> Result<PinholeCamera, GeometryError> {
        match self {
            Self::Rig(rig) => rig.camera(name, qpos),
            Self::Recorded(r) => {
                let cam = r
                    .cameras
                    .iter()
                    .find(|c| c.name == name)
                    .ok_or_else(|| GeometryError::UnknownCamera(name.to_owned()))?;
                let len = cam.frames.len();
                cam.frames
                    .get(t)
                    .cloned()
                    .ok_or(GeometryError::FrameOutOfRange { t, len })
            }
        }
    }

    /// Whether the models were recorded with the episode (for the labels' provenance).
    pub fn is_recorded(&self) -> bool {
        matches!(self, Self::Recorded(_))
    }
}
