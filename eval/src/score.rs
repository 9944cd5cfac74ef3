//! Each expert's Sensitivity Score, shared by both modes: `models::metrics::bimanual` does
//! the measuring (τ of both arms in the expert's camera, the smaller of the two arms'
//! adherence, one rule for unmeasurable frames) and the tally; this file wires the model's
//! experts and the report to it, and scores a run's record ([`score_recording`]): each
//! output expert E published is compared with τ from the *measured* joints of the ticks
//! after its frame was captured (first tick at or after the capture time, then 10 points
//! every `horizon_stride` ticks), projected into E's camera. Outputs whose horizon runs past
//! the run's end are not scored (no clamping: the arm is not at rest there). A tick whose
//! read was incomplete (a bus cycle late under load) takes the last complete read up to
//! `MAX_READ_GAP` ticks back; an output with a point of τ past such a gap is skipped.

use models::config::{ExpertConfig, RepresentationKind};
use models::geometry::{CameraModels, Horizon};
/// Decodes an expert's raw head in normalised image coordinates (the metrics' units).
pub(crate) use models::metrics::decode_normalised as decode;
use models::metrics::{
    AdherenceTally, ArmTraces, Unmeasurable, bimanual_adherence, defines_adherence,
};
use models::representation::Representation;
use runtime::system::record::{Recording, TickRecorder};

use super::error::EvalError;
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

/// The camera name an expert looks at (its index in the rig's order; `aloha-sim`'s, which
/// the bench's equals).
pub(crate) fn camera_name(expert: &ExpertConfig) -> &'static str {
    &midmoe_rig::Rig::aloha_sim().cameras()[expert.camera].name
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

/// How many ticks a point of τ may fall after the last complete joint read (the arms'
/// measured position is held over a short gap: a bus cycle late under load).
const MAX_READ_GAP: usize = 5;

/// For each tick, the latest tick at or before it whose read was complete, if it is at
/// most [`MAX_READ_GAP`] ticks back.
fn measured_ticks(ticks: &TickRecorder) -> Vec<Option<usize>> {
    let mut last = None;
    (0..ticks.len())
        .map(|k| {
            if ticks.complete(k) {
                last = Some(k);
            }
            last.filter(|&m| k - m <= MAX_READ_GAP)
        })
        .collect()
}

/// An output scored, kept for a plot.
pub(crate) struct Scored {
    /// The tick its horizon starts at.
    pub tick: usize,
    /// Which expert (index into the tallies).
    pub expert: usize,
    /// When its frame was captured, run clock.
    pub obs_ns: u64,
    pub rep: models::representation::Representation,
    pub traces: models::metrics::ArmTraces,
    pub adherence: Option<f32>,
}

/// SS from a run's record (module docs) into `tallies`; returns how many outputs were not
/// scored because their horizon ran past the end, and the first `keep` scored outputs of
/// each expert (for plots).
pub(crate) fn score_recording(
    scorer: &Scorer<'_>,
    rec: &Recording,
    tallies: &mut [ExpertTally],
    keep: usize,
) -> Result<(u64, Vec<Scored>), EvalError> {
    let ticks = &rec.ticks;
    let len = ticks.len();
    let horizon = scorer.horizon();
    let span = horizon.points * horizon.stride;
    let measured = measured_ticks(ticks);
    let qpos = |k: usize| {
        measured
            .get(k)
            .copied()
            .flatten()
            .map_or(&[][..], |m| ticks.qpos(m))
    };
    let mut unscored = 0;
    let mut kept = Vec::new();
    for (e, (tally, outputs)) in tallies.iter_mut().zip(&rec.experts).enumerate() {
        let mut kept_here = 0;
        for i in 0..outputs.len() {
            let Some((obs, k)) = outputs
                .obs_time_ns(i)
                .and_then(|t| Some((t, ticks.first_at_or_after(t)?)))
            else {
                unscored += 1;
                continue;
            };
            if k + span >= len {
                unscored += 1;
                continue;
            }
            let needed =
                std::iter::once(k).chain((1..=horizon.points).map(|p| k + p * horizon.stride));
            if !needed.into_iter().all(|q| measured[q].is_some()) {
                tally.skip(format!(
                    "output {i}: no complete joint read within {MAX_READ_GAP} ticks of a point of its horizon"
                ));
                continue;
            }
            let rep = match decode(tally.kind, outputs.head(i)) {
                Ok(rep) => rep,
                Err(why) => {
                    tally.skip(format!("output {i}: {why}"));
                    continue;
                }
            };
            let traces = scorer.traces(tally.camera, qpos, len, k)?;
            let outcome = scorer.adherence(&rep, &traces);
            tally.record(format_args!("output {i}"), &outcome);
            if kept_here < keep {
                kept.push(Scored {
                    tick: k,
                    expert: e,
                    obs_ns: obs,
                    adherence: outcome.as_ref().ok().copied(),
                    rep,
                    traces,
                });
                kept_here += 1;
            }
        }
    }
    Ok((unscored, kept))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_read_gaps_hold_the_last_measurement() {
        let mut t = TickRecorder::new(1, 16);
        let complete = [
            false, true, false, true, false, false, false, false, false, false, false,
        ];
        for (k, c) in complete.iter().enumerate() {
            t.record(k as u64, *c, &[k as f32]);
        }
        let m = measured_ticks(&t);
        assert_eq!(
            m,
            [
                None,
                Some(1),
                Some(1),
                Some(3),
                Some(3),
                Some(3),
                Some(3),
                Some(3),
                Some(3),
                None,
                None
            ]
        );
    }
}
