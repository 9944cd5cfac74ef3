//! Adherence of an achieved trajectory τ to one expert's representation (lower = follows
//! it more closely), exactly per the seed's appendix. Image coordinates are normalised.

use glam::{Quat, Vec2, Vec3};
use nalgebra::Point3;

use super::MetricError;
use crate::geometry::{PinholeCamera, TracePoint};
use crate::representation::{
    BoundingBox2D, GraspPlan, Representation, TraceDepthAware, TracePoseAware, TrajectoryTrace2D,
};

/// λ of the depth term in the depth-aware trace, in normalised image units per metre.
///
/// The seed introduces the weight but does not print it. 1.0 makes one metre of depth error
/// cost as much as one image width of position error. At the ALOHA cameras' working depths
/// (0.4–1 m, fx = 296 px at 640 px width) a lateral move of Δ metres shifts the image point
/// by about 0.46·Δ/z ∈ [0.46Δ, 1.2Δ] in u, so with λ_d = 1 a centimetre along the optical
/// axis counts about as much as a centimetre across it: neither term dominates.
pub const SEED_LAMBDA_DEPTH: f32 = 1.0;

/// The seed's weight of the orientation term in the grasp plan's adherence.
pub const GRASP_ORIENTATION_WEIGHT: f32 = 0.1;

/// Geodesic distance between rotations, `arccos(|⟨a, b⟩|)` in radians, in `[0, π/2]`;
/// `q` and `−q` (the same rotation) are at distance 0.
///
/// Computed in f64 as `2·atan2(‖a − b‖, ‖a + b‖)` after normalising both and flipping `b`
/// into `a`'s hemisphere: equal to `arccos(|⟨a, b⟩|)` for unit quaternions, but with full
/// precision near 0, where `arccos` of a rounded dot product is off by ~3e-4 rad in f32
/// (so `quat_distance(q, q)` is exactly 0). A zero quaternion is at π/2 from everything.
pub fn quat_distance(a: Quat, b: Quat) -> f32 {
    let (a, b) = (
        Vec4Like::from(a).normalized(),
        Vec4Like::from(b).normalized(),
    );
    let b = if a.dot(b) < 0.0 { b.neg() } else { b };
    let (diff, sum) = (a.sub(b).norm(), a.add(b).norm());
    (2.0 * diff.atan2(sum)) as f32
}

/// Quaternions as plain 4-vectors in f64 (glam's `Quat` arithmetic is the Hamilton product).
#[derive(Clone, Copy)]
struct Vec4Like([f64; 4]);

impl From<Quat> for Vec4Like {
    fn from(q: Quat) -> Self {
        Self([q.x, q.y, q.z, q.w].map(f64::from))
    }
}

impl Vec4Like {
    fn dot(self, o: Self) -> f64 {
        (0..4).map(|i| self.0[i] * o.0[i]).sum()
    }
    fn neg(self) -> Self {
        Self(self.0.map(|v| -v))
    }
    fn sub(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] - o.0[i]))
    }
    fn add(self, o: Self) -> Self {
        Self(std::array::from_fn(|i| self.0[i] + o.0[i]))
    }
    fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }
    fn normalized(self) -> Self {
        let n = self.norm();
        if n > 0.0 {
            Self(self.0.map(|v| v / n))
        } else {
            self
        }
    }
}

fn check_tau(tau: &[TracePoint]) -> Result<(), MetricError> {
    if tau.is_empty() {
        return Err(MetricError::EmptyTrajectory);
    }
    let finite = |p: &TracePoint| p.uv.is_finite() && p.depth.is_finite() && p.rotation.is_finite();
    if !tau.iter().all(finite) {
        return Err(MetricError::NonFinite {
            what: "achieved trajectory",
        });
    }
    Ok(())
}

fn check_finite(values: impl IntoIterator<Item = f32>) -> Result<(), MetricError> {
    if values.into_iter().all(f32::is_finite) {
        Ok(())
    } else {
        Err(MetricError::NonFinite {
            what: "expert representation",
        })
    }
}

fn check_lengths(expert: usize, tau: &[TracePoint]) -> Result<(), MetricError> {
    if expert != tau.len() {
        return Err(MetricError::LengthMismatch {
            expert,
            achieved: tau.len(),
        });
    }
    Ok(())
}

/// Bounding box 2D: `min over (x, y) ∈ τ of min over the four corners` of the Euclidean
/// distance (the seed's simplification of a point-to-box distance: a point inside the box
/// but away from its corners is not at 0).
pub fn bbox2d_adherence(b: &BoundingBox2D, tau: &[TracePoint]) -> Result<f32, MetricError> {
    check_tau(tau)?;
    check_finite([b.min.x, b.min.y, b.max.x, b.max.y])?;
    let corners = [
        Vec2::new(b.min.x, b.min.y),
        Vec2::new(b.min.x, b.max.y),
        Vec2::new(b.max.x, b.min.y),
        Vec2::new(b.max.x, b.max.y),
    ];
    Ok(tau
        .iter()
        .flat_map(|p| corners.iter().map(move |c| p.uv.distance(*c)))
        .fold(f32::INFINITY, f32::min))
}

/// Grasp plan: `min over τ of ‖(x, y) − (xc + u, yc + v)‖ + 0.1 · d_q(q_τ, q_E)`.
///
/// The expert predicts the box centroid and the grasp offset from it in **metres in the
/// frame of the camera it looks through** (`camera`, as posed at the state's time), and the
/// grasp orientation in that frame. `(xc, yc)` is the centroid's projection and
/// `(xc + u, yc + v)` the projection of `centroid + offset`: the grasp point in the image.
/// τ's rotations are the end effector's in the same camera frame, so both terms compare
/// like with like. Either point at or behind the camera is an error.
pub fn grasp_adherence(
    g: &GraspPlan,
    camera: &PinholeCamera,
    tau: &[TracePoint],
) -> Result<f32, MetricError> {
    check_tau(tau)?;
    check_finite(
        g.centroid
            .to_array()
            .into_iter()
            .chain(g.offset.to_array())
            .chain(g.rotation.to_array()),
    )?;
    let point = |v: Vec3| Point3::new(f64::from(v.x), f64::from(v.y), f64::from(v.z));
    // (xc, yc): checked to be in front of the camera, though only the sum is compared.
    camera.project_camera(&point(g.centroid))?;
    // (xc + u, yc + v): (u, v) is the offset's image displacement.
    let target = camera.project_camera(&point(g.centroid + g.offset))?.uv;
    Ok(tau
        .iter()
        .map(|p| {
            p.uv.distance(target) + GRASP_ORIENTATION_WEIGHT * quat_distance(p.rotation, g.rotation)
        })
        .fold(f32::INFINITY, f32::min))
}

/// Trajectory trace 2D: `(1/k) Σ_i ‖p_i^E − p_i^τ‖`; the trace and τ must have the same
/// number of points.
pub fn trace2d_adherence(t: &TrajectoryTrace2D, tau: &[TracePoint]) -> Result<f32, MetricError> {
    check_tau(tau)?;
    check_lengths(t.points.len(), tau)?;
    check_finite(t.points.iter().flat_map(|p| p.to_array()))?;
    let sum: f32 = t
        .points
        .iter()
        .zip(tau)
        .map(|(e, a)| e.distance(a.uv))
        .sum();
    Ok(sum / tau.len() as f32)
}

/// Trajectory trace depth-aware: `(1/k) Σ_i (‖p_i^E − p_i^τ‖ + λ_d |d_i^E − d_i^τ|)`
/// (λ_d inside the sum, as policy.md reads the appendix). `lambda_depth` ≥ 0, in
/// normalised image units per metre ([`SEED_LAMBDA_DEPTH`]).
pub fn trace_depth_adherence(
    t: &TraceDepthAware,
    tau: &[TracePoint],
    lambda_depth: f32,
) -> Result<f32, MetricError> {
    check_tau(tau)?;
    check_lengths(t.points.len(), tau)?;
    check_lambda_depth(lambda_depth)?;
    check_finite(t.points.iter().flat_map(|p| p.to_array()).chain(t.depth))?;
    let sum: f32 = t
        .points
        .iter()
        .zip(&t.depth)
        .zip(tau)
        .map(|((p, d), a)| p.distance(a.uv) + lambda_depth * (d - a.depth).abs())
        .sum();
    Ok(sum / tau.len() as f32)
}

fn check_lambda_depth(lambda_depth: f32) -> Result<(), MetricError> {
    if !lambda_depth.is_finite() {
        return Err(MetricError::NonFinite {
            what: "depth lambda",
        });
    }
    if lambda_depth < 0.0 {
        return Err(MetricError::Negative {
            what: "depth lambda",
            value: f64::from(lambda_depth),
        });
    }
    Ok(())
}

/// Trace pose-aware (the seed gives no formula): trace 2D plus the grasp plan's 0.1 weight
/// times the mean quaternion distance between corresponding orientations,
/// `(1/k) Σ_i (‖p_i^E − p_i^τ‖ + 0.1 · d_q(q_i^E, q_i^τ))`.
pub fn trace_pose_adherence(t: &TracePoseAware, tau: &[TracePoint]) -> Result<f32, MetricError> {
    check_tau(tau)?;
    check_lengths(t.points.len(), tau)?;
    check_finite(
        t.points
            .iter()
            .flat_map(|p| p.to_array())
            .chain(t.rotations.iter().flat_map(|q| q.to_array())),
    )?;
    let sum: f32 = t
        .points
        .iter()
        .zip(&t.rotations)
        .zip(tau)
        .map(|((p, q), a)| {
            p.distance(a.uv) + GRASP_ORIENTATION_WEIGHT * quat_distance(*q, a.rotation)
        })
        .sum();
    Ok(sum / tau.len() as f32)
}

/// Adherence of any representation, or `Ok(None)` for the kinds the seed defines none for
/// (bounding box 3D, keypoints, language). Trace pose-aware uses [`trace_pose_adherence`].
/// `camera` is the expert's camera (only the grasp plan uses it).
pub fn adherence(
    rep: &Representation,
    camera: &PinholeCamera,
    tau: &[TracePoint],
    lambda_depth: f32,
) -> Result<Option<f32>, MetricError> {
    Ok(Some(match rep {
        Representation::BoundingBox2D(b) => bbox2d_adherence(b, tau)?,
        Representation::Grasp(g) => grasp_adherence(g, camera, tau)?,
        Representation::Trace2D(t) => trace2d_adherence(t, tau)?,
        Representation::TracePose(t) => trace_pose_adherence(t, tau)?,
        Representation::TraceDepth(t) => trace_depth_adherence(t, tau, lambda_depth)?,
        Representation::BoundingBox3D(_)
        | Representation::Keypoints(_)
        | Representation::Language(_) => return Ok(None),
    }))
}
