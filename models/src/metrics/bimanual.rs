//! Adherence on the bimanual rig: τ of **both arms** from one frame in the expert's camera,
//! and the expert's adherence as the **smaller of the two arms'**. The seed's labels name no
//! arm (one trace, one box, one grasp per image of a bimanual robot), so an expert adheres
//! when it describes what either arm does: taking one arm would penalise an expert that
//! correctly follows the other.
//!
//! # Unmeasurable frames
//! A frame has no adherence for an expert — [`bimanual_adherence`] returns
//! [`Unmeasurable`], which says why — when
//! 1. the seed defines no adherence for the expert's kind (bbox3d, keypoints, language:
//!    [`Unmeasurable::NoAdherence`]; every frame of such an expert is unmeasurable), or
//! 2. the expert's head does not decode (a non-finite value: [`Unmeasurable::Undecodable`]),
//!    or
//! 3. neither arm is measurable ([`Unmeasurable::NoArm`], with each arm's reason). An arm is
//!    left out when its τ cannot be projected into the expert's camera (a point at or behind
//!    it) or the adherence to its τ is undefined (a grasp point behind the camera, a
//!    non-finite representation); the other arm's adherence is then the frame's.
//!
//! Every caller does the same with such a frame: it skips it — the frame takes no part in
//! the Sensitivity Score or the weights — and counts it in the expert's [`AdherenceTally`]
//! (case 1 in `unmeasured`, the others in `undefined` with the first reason).
//!
//! Geometry errors that are not about the frame — a qpos of the wrong length, non-finite
//! joints, an unknown camera, a frame past the episode's end — are errors of the input, not
//! unmeasurable frames: [`ArmTraces::new`] returns them, and the caller stops (or skips the
//! whole episode).

use std::fmt::Display;

use serde::{Deserialize, Serialize};

use super::{MetricError, adherence};
use crate::config::RepresentationKind;
use crate::geometry::{
    ArmSide, CameraModels, GeometryError, Horizon, PinholeCamera, TracePoint, achieved_trace,
};
use crate::representation::{Representation, RepresentationError};

/// τ of both arms from one frame, in one camera as posed at that frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmTraces {
    /// The camera τ is projected into (a wrist camera posed at the frame's qpos).
    pub camera: PinholeCamera,
    /// Left then right ([`ArmSide::BOTH`]); `Err` where the arm's τ has a point at or behind
    /// the camera.
    pub arms: [Result<Vec<TracePoint>, GeometryError>; 2],
}

impl ArmTraces {
    /// τ of both arms from frame `t` of a trajectory of `len` frames (`qpos(k)`: frame `k`'s
    /// 14 values) in the rig's camera `camera`, over `horizon` ([`achieved_trace`]).
    ///
    /// `Err` only for errors of the input (module docs): an arm whose τ fails for a reason
    /// of the frame ([`GeometryError::is_frame_local`]) is left out instead.
    pub fn new<'q, 'm>(
        models: impl Into<CameraModels<'m>>,
        camera: &str,
        qpos: impl Fn(usize) -> &'q [f32] + Copy,
        len: usize,
        t: usize,
        horizon: Horizon,
    ) -> Result<Self, GeometryError> {
        let models = models.into();
        let posed = models.camera(camera, t, qpos(t))?;
        let trace = |side| {
            let mut tau = Vec::with_capacity(horizon.points);
            match achieved_trace(models, camera, side, qpos, len, t, horizon, &mut tau) {
                Ok(()) => Ok(Ok(tau)),
                Err(e) if e.is_frame_local() => Ok(Err(e)),
                Err(e) => Err(e),
            }
        };
        Ok(Self {
            camera: posed,
            arms: [trace(ArmSide::Left)?, trace(ArmSide::Right)?],
        })
    }

    /// The arms' τ that could be projected.
    pub fn projected(&self) -> impl Iterator<Item = &[TracePoint]> {
        self.arms
            .iter()
            .filter_map(|a| a.as_ref().ok().map(Vec::as_slice))
    }
}

/// Why one arm has no adherence at a frame (the reason is kept as text in the tallies, so
/// each variant says its cause in its message).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmUnmeasurable {
    /// Its τ could not be projected into the expert's camera.
    #[error("τ of the {side:?} arm: {error}")]
    Trace {
        /// The arm.
        side: ArmSide,
        /// Why its τ could not be projected.
        error: GeometryError,
    },
    /// The adherence to its τ is undefined.
    #[error("{side:?} arm: {error}")]
    Adherence {
        /// The arm.
        side: ArmSide,
        /// Why the adherence is undefined.
        error: MetricError,
    },
}

/// Why a frame has no adherence for an expert (module docs: the rule).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Unmeasurable {
    /// The seed defines no adherence for this kind.
    #[error("the seed defines no adherence for {}", .0.name())]
    NoAdherence(RepresentationKind),
    /// The expert's head does not decode.
    #[error("the expert's head does not decode: {0}")]
    Undecodable(RepresentationError),
    /// Neither arm is measurable: left's reason, then right's.
    #[error("no arm is measurable: {}; {}", .0[0], .0[1])]
    NoArm(Box<[ArmUnmeasurable; 2]>),
}

/// Whether the seed defines an adherence for `kind` ([`adherence`] is `None` for the others).
pub fn defines_adherence(kind: RepresentationKind) -> bool {
    !matches!(
        kind,
        RepresentationKind::Bbox3d | RepresentationKind::Keypoints | RepresentationKind::Language
    )
}

/// A raw expert head decoded in normalised image coordinates, the metrics' units.
pub fn decode_normalised(
    kind: RepresentationKind,
    raw: &[f32],
) -> Result<Representation, RepresentationError> {
    Representation::decode(kind, raw, 1.0, 1.0)
}

fn kind_of(rep: &Representation) -> RepresentationKind {
    match rep {
        Representation::BoundingBox2D(_) => RepresentationKind::Bbox2d,
        Representation::BoundingBox3D(_) => RepresentationKind::Bbox3d,
        Representation::Grasp(_) => RepresentationKind::Grasp,
        Representation::Keypoints(_) => RepresentationKind::Keypoints,
        Representation::Trace2D(_) => RepresentationKind::Trace2d,
        Representation::TracePose(_) => RepresentationKind::TracePose,
        Representation::TraceDepth(_) => RepresentationKind::TraceDepth,
        Representation::Language(_) => RepresentationKind::Language,
    }
}

/// The adherence of `rep` (normalised image coordinates) to `traces`: the smaller of the two
/// arms' ([`adherence`] per arm, `lambda_depth` for the depth-aware trace), or why the frame
/// is unmeasurable (module docs). An `Ok` value is finite and ≥ 0.
pub fn bimanual_adherence(
    rep: &Representation,
    traces: &ArmTraces,
    lambda_depth: f32,
) -> Result<f32, Unmeasurable> {
    let kind = kind_of(rep);
    if !defines_adherence(kind) {
        return Err(Unmeasurable::NoAdherence(kind));
    }
    let per_arm = |(side, tau): (ArmSide, &Result<Vec<TracePoint>, GeometryError>)| {
        let tau = tau.as_ref().map_err(|error| ArmUnmeasurable::Trace {
            side,
            error: error.clone(),
        })?;
        let undefined = |error| ArmUnmeasurable::Adherence { side, error };
        match adherence(rep, &traces.camera, tau, lambda_depth) {
            Ok(Some(a)) if a.is_finite() => Ok(a),
            Ok(Some(_)) => Err(undefined(MetricError::NonFinite { what: "adherence" })),
            Ok(None) => Err(undefined(MetricError::Unsupported(kind))),
            Err(error) => Err(undefined(error)),
        }
    };
    let [left, right] = [0, 1].map(|i| per_arm((ArmSide::BOTH[i], &traces.arms[i])));
    match (left, right) {
        (Ok(a), Ok(b)) => Ok(a.min(b)),
        (Ok(a), Err(_)) | (Err(_), Ok(a)) => Ok(a),
        (Err(l), Err(r)) => Err(Unmeasurable::NoArm(Box::new([l, r]))),
    }
}

/// One expert's adherence over some frames (an episode, a run, or summed over a dataset):
/// its Sensitivity Score and what was left out, per the rule for unmeasurable frames.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AdherenceTally {
    /// Frames with an adherence.
    pub defined: u64,
    /// Frames left out: unmeasurable for a reason of the frame, or skipped by the caller.
    pub undefined: u64,
    /// Frames where the seed defines no adherence for the expert's kind.
    pub unmeasured: u64,
    /// Σ adherence over the defined frames (f64, so sums over a dataset stay exact enough).
    pub sum: f64,
    /// The largest adherence (the scale λ come from it).
    pub max: Option<f32>,
    /// Why the first undefined frame was left out, with where it was.
    pub first_undefined: Option<String>,
}

impl AdherenceTally {
    /// Adds one frame's outcome; `at` says where it is (`frame 12`, `output 3`) in the
    /// reason kept for the first undefined frame.
    pub fn record(&mut self, at: impl Display, outcome: &Result<f32, Unmeasurable>) {
        match outcome {
            Ok(a) => {
                self.defined += 1;
                self.sum += f64::from(*a);
                self.max = Some(self.max.map_or(*a, |m| m.max(*a)));
            }
            Err(Unmeasurable::NoAdherence(_)) => self.unmeasured += 1,
            Err(why) => self.skip(format_args!("{at}: {why}")),
        }
    }

    /// Counts a frame the caller left out before measuring it; `reason` says where and why.
    pub fn skip(&mut self, reason: impl Display) {
        self.undefined += 1;
        if self.first_undefined.is_none() {
            self.first_undefined = Some(reason.to_string());
        }
    }

    /// Adds another tally (a later episode): the same as recording its frames here.
    pub fn merge(&mut self, other: &AdherenceTally) {
        self.defined += other.defined;
        self.undefined += other.undefined;
        self.unmeasured += other.unmeasured;
        self.sum += other.sum;
        self.max = match (self.max, other.max) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
        if self.first_undefined.is_none() {
            self.first_undefined.clone_from(&other.first_undefined);
        }
    }

    /// SS(E): the mean adherence over the defined frames; `None` before the first.
    pub fn sensitivity_score(&self) -> Option<f64> {
        (self.defined > 0).then(|| self.sum / self.defined as f64)
    }
}

#[cfg(test)]
mod tests {
    use glam::{Quat, Vec2};
    use nalgebra::Isometry3;

    use super::*;

    fn camera() -> PinholeCamera {
        PinholeCamera {
            name: "expert".into(),
            width: 200,
            height: 100,
            fx: 100.0,
            fy: 50.0,
            cx: 100.0,
            cy: 50.0,
            world_from_camera: Isometry3::identity(),
        }
    }

    /// Ten τ points at `(u, v)`.
    fn tau(u: f32, v: f32) -> Vec<TracePoint> {
        vec![
            TracePoint {
                uv: Vec2::new(u, v),
                depth: 1.0,
                rotation: Quat::IDENTITY,
            };
            10
        ]
    }

    fn behind() -> GeometryError {
        GeometryError::BehindCamera {
            camera: "expert".into(),
            depth: -0.1,
        }
    }

    /// A trace at the image centre (raw 0 decodes to 0.5).
    fn centre_trace() -> Representation {
        decode_normalised(RepresentationKind::Trace2d, &[0.0; 20]).unwrap()
    }

    #[test]
    fn the_adherence_is_the_smaller_of_the_two_arms() {
        let traces = ArmTraces {
            camera: camera(),
            arms: [Ok(tau(0.5, 0.8)), Ok(tau(0.5, 0.6))],
        };
        let a = bimanual_adherence(&centre_trace(), &traces, 1.0).unwrap();
        assert!((a - 0.1).abs() < 1e-6, "{a}");
        // The same with the arms swapped.
        let swapped = ArmTraces {
            camera: camera(),
            arms: [Ok(tau(0.5, 0.6)), Ok(tau(0.5, 0.8))],
        };
        assert_eq!(bimanual_adherence(&centre_trace(), &swapped, 1.0), Ok(a));
    }

    #[test]
    fn an_arm_that_does_not_project_is_left_out() {
        let traces = ArmTraces {
            camera: camera(),
            arms: [Err(behind()), Ok(tau(0.5, 0.8))],
        };
        let a = bimanual_adherence(&centre_trace(), &traces, 1.0).unwrap();
        assert!((a - 0.3).abs() < 1e-6, "{a}");
        assert_eq!(traces.projected().count(), 1);
    }

    #[test]
    fn a_frame_where_no_arm_projects_is_unmeasurable_with_each_arms_reason() {
        let traces = ArmTraces {
            camera: camera(),
            arms: [Err(behind()), Err(behind())],
        };
        let why = bimanual_adherence(&centre_trace(), &traces, 1.0).unwrap_err();
        let Unmeasurable::NoArm(arms) = &why else {
            panic!("{why:?}");
        };
        assert!(matches!(
            arms[0],
            ArmUnmeasurable::Trace {
                side: ArmSide::Left,
                ..
            }
        ));
        assert!(matches!(
            arms[1],
            ArmUnmeasurable::Trace {
                side: ArmSide::Right,
                ..
            }
        ));
        let text = why.to_string();
        assert!(
            text.contains("Left arm") && text.contains("Right arm") && text.contains("behind"),
            "{text}"
        );
        // An arm whose adherence is undefined (a trace of the wrong length) counts as well.
        let short = ArmTraces {
            camera: camera(),
            arms: [Err(behind()), Ok(tau(0.5, 0.5)[..3].to_vec())],
        };
        assert!(matches!(
            bimanual_adherence(&centre_trace(), &short, 1.0),
            Err(Unmeasurable::NoArm(a)) if matches!(a[1], ArmUnmeasurable::Adherence {
                error: MetricError::LengthMismatch { .. }, ..
            })
        ));
    }

    #[test]
    fn kinds_without_an_adherence_are_unmeasurable_whatever_the_arms() {
        let traces = ArmTraces {
            camera: camera(),
            arms: [Ok(tau(0.5, 0.5)), Err(behind())],
        };
        for kind in [
            RepresentationKind::Bbox3d,
            RepresentationKind::Keypoints,
            RepresentationKind::Language,
        ] {
            let rep = decode_normalised(kind, &vec![0.0; kind.out_dim()]).unwrap();
            assert_eq!(
                bimanual_adherence(&rep, &traces, 1.0),
                Err(Unmeasurable::NoAdherence(kind))
            );
        }
    }

    #[test]
    fn defines_adherence_agrees_with_adherence_for_every_kind() {
        let kinds = [
            RepresentationKind::Bbox2d,
            RepresentationKind::Bbox3d,
            RepresentationKind::Grasp,
            RepresentationKind::Keypoints,
            RepresentationKind::Trace2d,
            RepresentationKind::TracePose,
            RepresentationKind::TraceDepth,
            RepresentationKind::Language,
        ];
        for kind in kinds {
            let rep = decode_normalised(kind, &vec![0.0; kind.out_dim()]).unwrap();
            assert_eq!(kind_of(&rep), kind);
            let a = adherence(&rep, &camera(), &tau(0.5, 0.5), 1.0);
            // The grasp point of a zero head may lie behind the camera: an error, not None.
            assert_eq!(!matches!(a, Ok(None)), defines_adherence(kind), "{kind:?}");
        }
    }

    #[test]
    fn the_tally_counts_each_outcome_and_keeps_the_first_reason() {
        let no_arm = Unmeasurable::NoArm(Box::new([
            ArmUnmeasurable::Trace {
                side: ArmSide::Left,
                error: behind(),
            },
            ArmUnmeasurable::Trace {
                side: ArmSide::Right,
                error: behind(),
            },
        ]));
        let mut t = AdherenceTally::default();
        assert_eq!(t.sensitivity_score(), None);
        t.record("frame 0", &Ok(0.5));
        t.record("frame 1", &Err(no_arm.clone()));
        t.record(
            "frame 2",
            &Err(Unmeasurable::NoAdherence(RepresentationKind::Language)),
        );
        t.skip("frame 3: no joint read");
        t.record("frame 4", &Ok(0.25));
        assert_eq!((t.defined, t.undefined, t.unmeasured), (2, 2, 1));
        assert_eq!(t.sensitivity_score(), Some(0.375));
        assert_eq!(t.max, Some(0.5));
        assert_eq!(
            t.first_undefined.as_deref(),
            Some(format!("frame 1: {no_arm}").as_str())
        );
    }

    #[test]
    fn tallies_merge_like_one_pass_over_everything() {
        let (mut a, mut b, mut all) = (
            AdherenceTally::default(),
            AdherenceTally::default(),
            AdherenceTally::default(),
        );
        for v in [0.5, 0.25] {
            a.record("frame 0", &Ok(v));
            all.record("frame 0", &Ok(v));
        }
        b.skip("frame 7: behind");
        all.skip("frame 7: behind");
        b.record("frame 8", &Ok(0.75));
        all.record("frame 8", &Ok(0.75));
        let mut merged = AdherenceTally::default();
        merged.merge(&a);
        merged.merge(&b);
        assert_eq!(merged, all);
        assert_eq!(merged.defined, 3);
        assert_eq!(merged.max, Some(0.75));
        assert_eq!(merged.sum, 1.5);
        assert_eq!(merged.first_undefined.as_deref(), Some("frame 7: behind"));
        // An expert with no frames keeps no maximum.
        let mut none = AdherenceTally::default();
        none.merge(&AdherenceTally::default());
        assert_eq!(none.max, None);
    }
}
