//! Pass 1 of `midmoe weights` for one episode: open it, run the experts over every frame
//! and let `models::metrics::measure_episode` measure each expert's adherence (the rule for
//! unmeasurable frames is there), then commit the episode's directory.

use std::ops::ControlFlow;
use std::path::Path;

use midmoe_episode::{Episode, ReplayError};
use models::geometry::GeometryError;
use models::metrics::{self, AdherenceTally, EpisodeMeasure, EpisodePass, FrameExperts};
use models::representation::{Representation, RepresentationError};
use serde::{Deserialize, Serialize};

use crate::episodes::{self, EpisodeFile, StagedDir};
use crate::experts::Experts;
use crate::{DatasetError, Progress};

/// `OUT/<episode>/episode.json`: written last into the staged directory, so its presence
/// with matching inputs means the episode is complete.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct EpisodeRecord {
    pub inputs: serde_json::Value,
    pub episode: String,
    pub file: String,
    pub frames: usize,
    pub experts: Vec<AdherenceTally>,
}

/// Why one episode was skipped (its input is unreadable or malformed).
#[derive(Debug, thiserror::Error)]
pub(crate) enum EpisodeError {
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error("frame {t}: {source}")]
    Geometry {
        t: usize,
        #[source]
        source: GeometryError,
    },
    #[error("qpos rows have {got} values, the ALOHA layout needs 14")]
    QposWidth { got: usize },
}

/// Why an episode has no record.
pub(crate) enum Skip {
    /// Its input is unreadable or malformed: skip it.
    Episode(EpisodeError),
    /// The test hook stopped the run before this frame (nothing of the episode written).
    Stopped { frame: usize },
    /// The run cannot go on (the output cannot be written).
    Run(DatasetError),
}

impl From<EpisodeError> for Skip {
    fn from(e: EpisodeError) -> Self {
        Self::Episode(e)
    }
}

impl From<DatasetError> for Skip {
    fn from(e: DatasetError) -> Self {
        Self::Run(e)
    }
}

/// The experts' outputs on an episode's frames, each camera's frame read once per time step.
struct EpisodeFrames<'e> {
    episode: &'e Episode,
    experts: &'e mut Experts,
    /// Which of the episode's opened cameras each expert looks through.
    slot: Vec<usize>,
    /// One frame per opened camera, and the time step it holds.
    frames: Vec<Vec<u8>>,
    held: Vec<Option<usize>>,
    shape: (usize, usize),
}

impl FrameExperts for EpisodeFrames<'_> {
    type Error = Skip;

    fn representation(
        &mut self,
        t: usize,
        expert: usize,
    ) -> Result<Result<Representation, RepresentationError>, Skip> {
        let c = self.slot[expert];
        if self.held[c] != Some(t) {
            self.episode
                .read_frame(c, t, &mut self.frames[c])
                .map_err(EpisodeError::Replay)?;
            self.held[c] = Some(t);
        }
        let (h, w) = self.shape;
        Ok(self.experts.run(expert, &self.frames[c], h, w)?)
    }
}

/// Runs the experts over `file` and commits `out/<stem>/` with adherence.npy and
/// episode.json. `progress` comes with this episode's (index, total); `stop_midway` is the
/// test hook: the pass stops half-way through the episode ([`Skip::Stopped`]), before
/// anything of it is written, as a kill would leave it.
pub(crate) fn compute(
    measure: &EpisodeMeasure<'_>,
    experts: &mut Experts,
    file: &EpisodeFile,
    out: &Path,
    inputs: serde_json::Value,
    (progress, (index, total)): (&mut dyn Progress, (usize, usize)),
    stop_midway: bool,
) -> Result<EpisodeRecord, Skip> {
    // The cameras this model looks through, each opened once.
    let mut names: Vec<&str> = Vec::new();
    for n in measure.cameras {
        if !names.contains(&n.as_str()) {
            names.push(n);
        }
    }
    let slot: Vec<usize> = measure
        .cameras
        .iter()
        .filter_map(|n| names.iter().position(|m| m == n))
        .collect();
    let episode = Episode::open_with_cameras(&file.path, &names).map_err(EpisodeError::Replay)?;
    if episode.dim() != 14 {
        return Err(EpisodeError::QposWidth { got: episode.dim() }.into());
    }
    let (len, (h, w)) = (episode.len(), episode.image_shape());
    let n = experts.len();
    progress.start(index, total, &file.stem, len);
    let stop_at_frame = stop_midway.then_some(len / 2);
    let mut frames = EpisodeFrames {
        episode: &episode,
        experts,
        slot,
        frames: vec![vec![0; h * w * 3]; names.len()],
        held: vec![None; names.len()],
        shape: (h, w),
    };
    let before_frame = |t: usize| {
        if stop_at_frame == Some(t) {
            return ControlFlow::Break(());
        }
        progress.set_step(t);
        ControlFlow::Continue(())
    };
    let pass =
        metrics::measure_episode(measure, |k| episode.qpos(k), len, &mut frames, before_frame)
            .map_err(|e| match e {
                metrics::EpisodeError::Geometry { t, source } => {
                    Skip::Episode(EpisodeError::Geometry { t, source })
                }
                metrics::EpisodeError::Experts(skip) => skip,
            })?;
    let measured = match pass {
        EpisodePass::Complete(measured) => measured,
        EpisodePass::Stopped { frame } => return Err(Skip::Stopped { frame }),
    };
    let record = EpisodeRecord {
        inputs,
        episode: file.stem.clone(),
        file: file.file_name.clone(),
        frames: len,
        experts: measured.tallies,
    };
    let staged = StagedDir::create(out, &file.stem)?;
    episodes::write_npy(
        &staged.path().join("adherence.npy"),
        &[len, n],
        &measured.adherence,
    )?;
    let json = serde_json::to_value(&record).map_err(|source| DatasetError::Json {
        path: staged.path().join("episode.json"),
        source,
    })?;
    episodes::write_json(&staged.path().join("episode.json"), &json)?;
    staged.commit()?;
    Ok(record)
}
