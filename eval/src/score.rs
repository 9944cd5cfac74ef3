//! Each expert's Sensitivity Score, shared by both modes: `models::metrics::bimanual` does
//! the measuring (τ of both arms in the expert's camera, the smaller of the two arms'
//! adherence, one rule for unmeasurable frames) and the tally; this file wires the model's
//! experts and the report to it.

use glam::Vec2;
use models::config::{ExpertConfig, RepresentationKind};
use models::geometry::{CameraModels, Horizon};
/// Decodes an expert's raw head in normalised image coordinates (the metrics' units).
pub(crate) use models::metrics::decode_normalised as decode;
use models::metrics::{
    AdherenceTally, ArmTraces, Unmeasurable, bimanual_adherence, defines_adherence,
};
use models::representation::Representation;
use runtime::observe::ALOHA_CAMERA_NAMES;

use super::EvalError;
use super::report::ExpertScore;

/// Computes τ and adherence for the experts of one model.
pub(crate) struct Scorer<'r> {
    models: CameraModels<'r>,
    horizon: Horizon,
    lambda_depth: f32,
}

impl<'r> Scorer<'r> {
    pub fn new(
        models: impl Into<CameraModels<'r>>,
        horizon_stride: usize,
        lambda_depth: f32,
    ) -> Self {
        Self {
            models: models.into(),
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
    ) -> Result<ArmTraces, EvalError> {
        Ok(ArmTraces::new(
            self.models,
            camera,
            qpos,
            len,
            t,
            self.horizon,
        )?)
    }

    /// Adherence of `rep` (normalised image coordinates) to `traces`, or why the frame is
    /// unmeasurable.
    pub fn adherence(&self, rep: &Representation, traces: &ArmTraces) -> Result<f32, Unmeasurable> {
        bimanual_adherence(rep, traces, self.lambda_depth)
    }
}

/// The camera name an expert looks at (its index in the ALOHA order).
pub(crate) fn camera_name(expert: &ExpertConfig) -> &'static str {
    ALOHA_CAMERA_NAMES[expert.camera]
}

/// A normalised point in a `w × h` canvas's pixels.
pub(crate) fn to_canvas(p: Vec2, w: f32, h: f32) -> (f32, f32) {
    (p.x * w, p.y * h)
}

/// One expert's running Sensitivity Score, with the expert it is of.
pub(crate) struct ExpertTally {
    pub index: usize,
    pub kind: RepresentationKind,
    pub camera: &'static str,
    tally: AdherenceTally,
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
                tally: AdherenceTally::default(),
            })
            .collect()
    }

    /// Adds one frame's outcome; `at` says where it is, for the reason of a skip.
    pub fn record(&mut self, at: impl std::fmt::Display, outcome: &Result<f32, Unmeasurable>) {
        self.tally.record(at, outcome);
    }

    /// Counts a frame left out before it was measured; `why` says where and why.
    pub fn skip(&mut self, why: String) {
        self.tally.skip(why);
    }

    /// The adherence so far.
    pub fn tally(&self) -> &AdherenceTally {
        &self.tally
    }

    /// Adds another run's adherence of the same expert.
    pub fn merge(&mut self, other: &AdherenceTally) {
        self.tally.merge(other);
    }

    pub fn finish(&self) -> ExpertScore {
        let t = &self.tally;
        ExpertScore {
            index: self.index,
            kind: self.kind.name(),
            camera: self.camera.to_owned(),
            ss: t.sensitivity_score(),
            defined: defines_adherence(self.kind),
            samples: t.defined,
            skipped: t.undefined,
            first_skip: t.first_undefined.clone(),
        }
    }
}
