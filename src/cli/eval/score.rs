//! Adherence of one expert's representation to the achieved trajectory, and the running
//! Sensitivity Score per expert — shared by both modes.
//!
//! τ comes from joint positions (FK of each arm, projected into the expert's camera as
//! posed at the representation's frame). The representation does not say which arm it
//! is about, so the adherence is the smaller of the two arms' (the arm that follows it
//! more closely). An arm whose τ cannot be projected (a point at or behind the camera) is
//! left out; a frame where neither arm projects is counted as skipped, with the reason.

use glam::Vec2;
use models::config::{ExpertConfig, RepresentationKind};
use models::geometry::{ArmSide, Horizon, PinholeCamera, RigConfig, TracePoint, achieved_trace};
use models::metrics::{SensitivityScore, adherence};
use models::representation::Representation;
use runtime::observe::ALOHA_CAMERA_NAMES;

use super::EvalError;
use super::report::ExpertScore;

/// τ of both arms from one frame, in the expert's camera.
pub(crate) struct Traces {
    pub camera: PinholeCamera,
    /// Left then right; None where the arm's τ could not be projected.
    pub arms: [Option<Vec<TracePoint>>; 2],
    /// Why an arm's τ is missing.
    pub errors: Vec<String>,
}

/// Computes τ and adherence for the experts of one model.
pub(crate) struct Scorer<'r> {
    rig: &'r RigConfig,
    horizon: Horizon,
    lambda_depth: f32,
}

impl<'r> Scorer<'r> {
    pub fn new(rig: &'r RigConfig, horizon_stride: usize, lambda_depth: f32) -> Self {
        Self {
            rig,
            horizon: Horizon {
                points: models::config::TRACE_POINTS,
                stride: horizon_stride,
            },
            lambda_depth,
        }
    }

    pub fn horizon(&self) -> Horizon {
        self.horizon
    }

    /// τ of both arms from frame `t` of a trajectory of `len` frames (`qpos(k)`: frame k's
    /// 14 values) in camera `camera`.
    pub fn traces<'a>(
        &self,
        camera: &str,
        qpos: impl Fn(usize) -> &'a [f32] + Copy,
        len: usize,
        t: usize,
    ) -> Result<Traces, EvalError> {
        let cam = self.rig.camera(camera, qpos(t))?;
        let mut arms = [None, None];
        let mut errors = Vec::new();
        for (slot, side) in arms.iter_mut().zip([ArmSide::Left, ArmSide::Right]) {
            let mut tau = Vec::with_capacity(self.horizon.points);
            match achieved_trace(self.rig, camera, side, qpos, len, t, self.horizon, &mut tau) {
                Ok(()) => *slot = Some(tau),
                Err(e) => errors.push(format!("{side:?} arm: {e}")),
            }
        }
        Ok(Traces {
            camera: cam,
            arms,
            errors,
        })
    }

    /// Adherence of `rep` (normalised image coordinates) to `traces`: the smaller over the
    /// arms. `Ok(None)`: the seed defines no adherence for this kind. `Err` with the
    /// reasons when no arm's τ exists.
    pub fn adherence(&self, rep: &Representation, traces: &Traces) -> Result<Option<f32>, String> {
        let mut best: Option<f32> = None;
        let mut errors = traces.errors.clone();
        for tau in traces.arms.iter().flatten() {
            match adherence(rep, &traces.camera, tau, self.lambda_depth) {
                Ok(None) => return Ok(None),
                Ok(Some(a)) => best = Some(best.map_or(a, |b| b.min(a))),
                Err(e) => errors.push(e.to_string()),
            }
        }
        match best {
            Some(a) => Ok(Some(a)),
            None => {
                errors.dedup();
                Err(errors.join("; "))
            }
        }
    }
}

/// The camera name an expert looks at (its index in the ALOHA order).
pub(crate) fn camera_name(expert: &ExpertConfig) -> &'static str {
    ALOHA_CAMERA_NAMES[expert.camera]
}

/// Decodes an expert's raw head in normalised image coordinates (the metrics' units).
pub(crate) fn decode(kind: RepresentationKind, raw: &[f32]) -> Result<Representation, String> {
    Representation::decode(kind, raw, 1.0, 1.0).map_err(|e| e.to_string())
}

/// A normalised point in a `w × h` canvas's pixels.
pub(crate) fn to_canvas(p: Vec2, w: f32, h: f32) -> (f32, f32) {
    (p.x * w, p.y * h)
}

/// The running Sensitivity Score of one expert.
pub(crate) struct ExpertTally {
    pub index: usize,
    pub kind: RepresentationKind,
    pub camera: &'static str,
    /// None: the seed defines no adherence for this kind.
    pub ss: Option<SensitivityScore>,
    pub skipped: u64,
    pub first_skip: Option<String>,
}

impl ExpertTally {
    pub fn for_model(experts: &[ExpertConfig]) -> Vec<Self> {
        experts
            .iter()
            .enumerate()
            .map(|(index, e)| Self {
                index,
                kind: e.kind,
                camera: camera_name(e),
                ss: Some(SensitivityScore::new(e.kind)),
                skipped: 0,
                first_skip: None,
            })
            .collect()
    }

    /// Adds one frame's outcome.
    pub fn add(&mut self, outcome: Result<Option<f32>, String>) -> Result<(), EvalError> {
        match outcome {
            Ok(Some(a)) => {
                if let Some(ss) = &mut self.ss {
                    ss.add(a)?;
                }
            }
            Ok(None) => self.ss = None,
            Err(why) => self.skip(why),
        }
        Ok(())
    }

    pub fn skip(&mut self, why: String) {
        self.skipped += 1;
        if self.first_skip.is_none() {
            self.first_skip = Some(why);
        }
    }

    pub fn finish(&self) -> ExpertScore {
        let (ss, samples) = match &self.ss {
            Some(s) => (s.score().ok(), s.count()),
            None => (None, 0),
        };
        ExpertScore {
            index: self.index,
            kind: self.kind.name(),
            camera: self.camera.to_owned(),
            ss,
            defined: self.ss.is_some(),
            samples,
            skipped: self.skipped,
            first_skip: self.first_skip.clone(),
        }
    }
}
