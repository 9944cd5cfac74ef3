//! The achieved trajectory τ: future end-effector poses from recorded joint positions,
//! through FK, projected into one camera.

use glam::{Quat, Vec2};
use nalgebra::Point3;

use super::{ArmSide, CameraModels, GeometryError};

/// Trace horizon: `points` future poses, one every `stride` timesteps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Horizon {
    /// Future poses in the trace.
    pub points: usize,
    /// Timesteps between consecutive poses (the first is `stride` steps ahead).
    pub stride: usize,
}

impl Horizon {
    /// The seed's traces: 10 points, one every 10 timesteps (0.2 s apart at 50 Hz).
    pub const SEED: Horizon = Horizon {
        points: 10,
        stride: 10,
    };
}

/// One achieved-trajectory point in a camera: image position, depth and end-effector
/// orientation in the camera frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TracePoint {
    /// Normalised image coordinates.
    pub uv: Vec2,
    /// Metres along the camera's optical axis.
    pub depth: f32,
    /// `camera_from_end_effector` rotation.
    pub rotation: Quat,
}

/// τ: the end effector of `side` at `qpos(t + stride·(i+1))` for `i in 0..points`,
/// projected into `camera` as posed at time `t` (a wrist camera at frame `t`'s qpos).
///
/// Indices past the episode's end clamp to the last frame: the demonstration is over and
/// the arm is taken to be at rest there, so a frame near the end still gets a full-length
/// τ (as the seed's fixed-size traces need). `qpos(k)` returns frame `k`'s 14 values;
/// `len` frames exist. `out` is cleared first and left empty on error.
#[allow(clippy::too_many_arguments)] // the contract's signature (api6.md)
pub fn achieved_trace<'a, 'm>(
    models: impl Into<CameraModels<'m>>,
    camera: &str,
    side: ArmSide,
    qpos: impl Fn(usize) -> &'a [f32],
    len: usize,
    t: usize,
    horizon: Horizon,
    out: &mut Vec<TracePoint>,
) -> Result<(), GeometryError> {
    out.clear();
    let result = fill_trace(models.into(), camera, side, qpos, len, t, horizon, out);
    if result.is_err() {
        out.clear();
    }
    result
}

#[allow(clippy::too_many_arguments)]
fn fill_trace<'a>(
    models: CameraModels<'_>,
    camera: &str,
    side: ArmSide,
    qpos: impl Fn(usize) -> &'a [f32],
    len: usize,
    t: usize,
    horizon: Horizon,
    out: &mut Vec<TracePoint>,
) -> Result<(), GeometryError> {
    if len == 0 || horizon.points == 0 {
        return Err(GeometryError::EmptyTrajectory);
    }
    if horizon.stride == 0 {
        return Err(GeometryError::ZeroStride);
    }
    if t >= len {
        return Err(GeometryError::FrameOutOfRange { t, len });
    }
    let arms = models.arms();
    let cam = models.camera(camera, t, qpos(t))?;
    let camera_from_world = cam.world_from_camera.inverse();
    out.reserve(horizon.points);
    for i in 0..horizon.points {
        let k = t
            .saturating_add(horizon.stride.saturating_mul(i + 1))
            .min(len - 1);
        let ee = arms.end_effector(qpos(k), side)?;
        let p = ee.translation.vector;
        let image = cam.project_world(&Point3::from(p))?;
        let r = (camera_from_world.rotation * ee.rotation).into_inner();
        out.push(TracePoint {
            uv: image.uv,
            depth: image.depth,
            rotation: Quat::from_xyzw(r.i as f32, r.j as f32, r.k as f32, r.w as f32).normalize(),
        });
    }
    Ok(())
}
