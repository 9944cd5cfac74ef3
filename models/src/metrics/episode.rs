//! The self-consistency weights of one recorded episode, in two steps: every expert's
//! adherence at every frame ([`measure_episode`]: τ of both arms from the recorded qpos,
//! [`bimanual_adherence`] against each expert's output), then — once λ is known, which for
//! the scale λ takes a whole dataset — each frame's weight ([`episode_weights`]).
//!
//! Nothing here reads or writes files: the caller hands in the episode's qpos and each
//! frame's expert outputs ([`FrameExperts`]), and gets the values back.

use std::ops::ControlFlow;

use super::bimanual::{
    AdherenceTally, ArmTraces, Unmeasurable, bimanual_adherence, defines_adherence,
};
use super::{Lambdas, MetricError, self_consistency_weight};
use crate::config::RepresentationKind;
use crate::geometry::{CameraModels, GeometryError, Horizon};
use crate::representation::{Representation, RepresentationError};

/// What every episode of a pass shares.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeMeasure<'a> {
    /// The cameras and arm bases τ is computed on (the rig, or the episode's own).
    pub cameras_from: CameraModels<'a>,
    /// τ's points and their spacing.
    pub horizon: Horizon,
    /// λ of the depth-aware trace's depth term.
    pub lambda_depth: f32,
    /// Each expert's camera (a rig camera's name), in the model's order.
    pub cameras: &'a [String],
}

/// Each frame's expert outputs, as the caller computes them (it runs the experts on the
/// episode's images).
pub trait FrameExperts {
    /// Why the pass must stop (an unreadable frame, an expert that failed to run).
    type Error;

    /// Expert `expert`'s representation at frame `t`, in normalised image coordinates
    /// ([`super::decode_normalised`]); the inner `Err` when its head does not decode (that
    /// frame is then unmeasurable for the expert). Frames are asked for in order.
    fn representation(
        &mut self,
        t: usize,
        expert: usize,
    ) -> Result<Result<Representation, RepresentationError>, Self::Error>;
}

/// One episode's adherence.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeAdherence {
    /// Frames in the episode.
    pub frames: usize,
    /// Experts (columns).
    pub experts: usize,
    /// Row-major `[frames × experts]`; NaN where the frame is unmeasurable for the expert.
    pub adherence: Vec<f32>,
    /// Per expert, over the episode.
    pub tallies: Vec<AdherenceTally>,
}

/// How a pass over an episode ended.
#[derive(Debug, Clone, PartialEq)]
pub enum EpisodePass {
    /// Every frame was measured.
    Complete(EpisodeAdherence),
    /// The caller's `before_frame` stopped the pass before frame `frame`.
    Stopped {
        /// The first frame not measured.
        frame: usize,
    },
}

/// Why a pass over an episode failed.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError<E> {
    /// τ could not be computed at a frame for a reason of the input (the rule of
    /// [`super::bimanual`]: not an unmeasurable frame).
    #[error("frame {t}")]
    Geometry {
        /// The frame.
        t: usize,
        /// What was wrong.
        #[source]
        source: GeometryError,
    },
    /// The caller's [`FrameExperts`] failed.
    #[error(transparent)]
    Experts(E),
}

/// Every expert's adherence at every frame of an episode of `len` frames (`qpos(k)`: frame
/// `k`'s 14 values), unmeasurable frames NaN and counted per the rule of
/// [`super::bimanual`].
///
/// `before_frame(t)` is called before each frame `t` and once more with `len` at the end
/// (for progress); [`ControlFlow::Break`] stops the pass there with
/// [`EpisodePass::Stopped`].
pub fn measure_episode<'q, X: FrameExperts>(
    shared: &EpisodeMeasure<'_>,
    qpos: impl Fn(usize) -> &'q [f32] + Copy,
    len: usize,
    experts: &mut X,
    mut before_frame: impl FnMut(usize) -> ControlFlow<()>,
) -> Result<EpisodePass, EpisodeError<X::Error>> {
    // Each camera's τ once per frame, however many experts look through it.
    let mut cameras: Vec<&str> = Vec::new();
    for name in shared.cameras {
        if !cameras.contains(&name.as_str()) {
            cameras.push(name);
        }
    }
    let slot: Vec<usize> = shared
        .cameras
        .iter()
        .filter_map(|n| cameras.iter().position(|m| m == n))
        .collect();
    let n = shared.cameras.len();
    let mut adherence = vec![f32::NAN; len * n];
    let mut tallies = vec![AdherenceTally::default(); n];
    let mut traces = Vec::with_capacity(cameras.len());
    for t in 0..len {
        if before_frame(t).is_break() {
            return Ok(EpisodePass::Stopped { frame: t });
        }
        traces.clear();
        for name in &cameras {
            let at_t = ArmTraces::new(shared.cameras_from, name, qpos, len, t, shared.horizon)
                .map_err(|source| EpisodeError::Geometry { t, source })?;
            traces.push(at_t);
        }
        for (j, &c) in slot.iter().enumerate() {
            let outcome = match experts
                .representation(t, j)
                .map_err(EpisodeError::Experts)?
            {
                Ok(rep) => bimanual_adherence(&rep, &traces[c], shared.lambda_depth),
                Err(e) => Err(Unmeasurable::Undecodable(e)),
            };
            if let Ok(a) = outcome {
                adherence[t * n + j] = a;
            }
            tallies[j].record(format_args!("frame {t}"), &outcome);
        }
    }
    // The end, for progress; there is nothing left to stop.
    let _ = before_frame(len);
    Ok(EpisodePass::Complete(EpisodeAdherence {
        frames: len,
        experts: n,
        adherence,
        tallies,
    }))
}

/// Each frame's self-consistency weight from its row of `adherence` (`[frames × experts]`,
/// columns of kinds `kinds`): the weight over the experts measured there (finite, and of a
/// kind the seed defines an adherence for); NaN for a frame with none.
pub fn episode_weights(
    adherence: &[f32],
    kinds: &[RepresentationKind],
    lambdas: &Lambdas,
) -> Result<Vec<f32>, MetricError> {
    if kinds.is_empty() {
        return Ok(Vec::new());
    }
    let mut weights = Vec::with_capacity(adherence.len() / kinds.len());
    let mut pairs = Vec::with_capacity(kinds.len());
    for row in adherence.chunks_exact(kinds.len()) {
        pairs.clear();
        for (&kind, &a) in kinds.iter().zip(row) {
            if defines_adherence(kind) && a.is_finite() {
                pairs.push((kind, a));
            }
        }
        weights.push(if pairs.is_empty() {
            f32::NAN
        } else {
            self_consistency_weight(&pairs, lambdas)?
        });
    }
    Ok(weights)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::RigConfig;
    use crate::metrics::decode_normalised;

    /// Experts that output a fixed raw head per expert, counting the frames asked for.
    struct Fixed {
        kinds: Vec<RepresentationKind>,
        raw: Vec<Vec<f32>>,
        asked: Vec<(usize, usize)>,
    }

    impl FrameExperts for Fixed {
        type Error = String;
        fn representation(
            &mut self,
            t: usize,
            expert: usize,
        ) -> Result<Result<Representation, RepresentationError>, String> {
            self.asked.push((t, expert));
            Ok(decode_normalised(self.kinds[expert], &self.raw[expert]))
        }
    }

    fn experts(kinds: &[RepresentationKind]) -> Fixed {
        let mut raw: Vec<Vec<f32>> = kinds.iter().map(|k| vec![0.0; k.out_dim()]).collect();
        // The second trace's head is NaN: it never decodes.
        if let Some(r) = raw.get_mut(1) {
            r[0] = f32::NAN;
        }
        Fixed {
            kinds: kinds.to_vec(),
            raw,
            asked: Vec::new(),
        }
    }

    #[test]
    fn an_episode_measures_every_frame_by_the_one_rule() {
        let rig = RigConfig::aloha();
        let qpos = vec![vec![0.0f32; 14]; 30];
        let kinds = [
            RepresentationKind::Trace2d,
            RepresentationKind::Trace2d,
            RepresentationKind::Language,
        ];
        let cameras = vec!["cam_high".to_owned(); 3];
        let shared = EpisodeMeasure {
            cameras_from: (&rig).into(),
            horizon: Horizon::SEED,
            lambda_depth: 1.0,
            cameras: &cameras,
        };
        let mut x = experts(&kinds);
        let mut progress = Vec::new();
        let pass = measure_episode(
            &shared,
            |k| &qpos[k],
            qpos.len(),
            &mut x,
            |t| {
                progress.push(t);
                ControlFlow::Continue(())
            },
        )
        .unwrap();
        let EpisodePass::Complete(ep) = pass else {
            panic!("{pass:?}")
        };
        assert_eq!((ep.frames, ep.experts, ep.adherence.len()), (30, 3, 90));
        assert_eq!(progress, (0..=30).collect::<Vec<_>>());
        // Expert 0: the same value as the one-frame rule gives.
        let traces = ArmTraces::new(&rig, "cam_high", |k| &qpos[k], 30, 0, Horizon::SEED).unwrap();
        let trace = decode_normalised(RepresentationKind::Trace2d, &[0.0; 20]).unwrap();
        let want = bimanual_adherence(&trace, &traces, 1.0).unwrap();
        assert_eq!(ep.adherence[0], want);
        assert_eq!(ep.tallies[0].defined, 30);
        // Expert 1 never decodes, expert 2 has no adherence: NaN, counted with the reason.
        assert!(
            ep.adherence
                .chunks(3)
                .all(|r| r[1].is_nan() && r[2].is_nan())
        );
        assert_eq!((ep.tallies[1].undefined, ep.tallies[1].defined), (30, 0));
        let why = ep.tallies[1].first_undefined.as_deref().unwrap();
        assert!(
            why.starts_with("frame 0: ") && why.contains("decode"),
            "{why}"
        );
        assert_eq!((ep.tallies[2].unmeasured, ep.tallies[2].undefined), (30, 0));
        // The frames were asked for in order.
        assert_eq!(x.asked.len(), 90);
        assert!(x.asked.windows(2).all(|w| w[0] <= w[1]));

        // Weights from the rows: only expert 0 is measured on every frame.
        let lambdas = Lambdas::paper();
        let w = episode_weights(&ep.adherence, &kinds, &lambdas).unwrap();
        let one = self_consistency_weight(&[(RepresentationKind::Trace2d, want)], &lambdas);
        assert_eq!(w.len(), 30);
        assert_eq!(w[0], one.unwrap());
    }

    #[test]
    fn the_caller_can_stop_the_pass_and_geometry_errors_name_the_frame() {
        let rig = RigConfig::aloha();
        let qpos = vec![vec![0.0f32; 14]; 10];
        let cameras = vec!["cam_high".to_owned()];
        let shared = EpisodeMeasure {
            cameras_from: (&rig).into(),
            horizon: Horizon::SEED,
            lambda_depth: 1.0,
            cameras: &cameras,
        };
        let mut x = experts(&[RepresentationKind::Bbox2d]);
        let pass = measure_episode(
            &shared,
            |k| &qpos[k],
            10,
            &mut x,
            |t| {
                if t == 5 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        )
        .unwrap();
        assert_eq!(pass, EpisodePass::Stopped { frame: 5 });
        assert_eq!(x.asked.len(), 5);

        // A qpos of the wrong length is the input's error, not an unmeasurable frame.
        let short = [vec![0.0f32; 14], vec![0.0f32; 3]];
        let e = measure_episode(
            &shared,
            |k| &short[k],
            2,
            &mut x,
            |_| ControlFlow::Continue(()),
        )
        .unwrap_err();
        assert!(
            matches!(
                e,
                EpisodeError::Geometry {
                    t: 0,
                    source: GeometryError::QposLength { .. }
                }
            ),
            "{e:?}"
        );
    }

    #[test]
    fn a_frame_without_a_measured_expert_has_no_weight() {
        let kinds = [RepresentationKind::Bbox2d, RepresentationKind::Language];
        let rows = [0.1, 0.0, f32::NAN, 0.0];
        let w = episode_weights(&rows, &kinds, &Lambdas::uniform()).unwrap();
        assert_eq!(w.len(), 2);
        assert!(w[0] > 0.0 && w[0] <= 1.0, "{w:?}");
        assert!(
            w[1].is_nan(),
            "language takes no part, bbox2d is NaN: {w:?}"
        );
        assert!(
            episode_weights(&rows, &[], &Lambdas::uniform())
                .unwrap()
                .is_empty()
        );
    }
}
