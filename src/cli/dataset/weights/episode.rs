//! Pass 1 of `midmoe weights` for one episode: run the experts over every frame, compute
//! each expert's adherence to τ (minimum over the two arms), commit the episode's directory.

use std::path::Path;

use models::geometry::{ArmSide, Bimanual, GeometryError, Horizon, RigConfig, TracePoint};
use models::metrics::{SEED_LAMBDA_DEPTH, adherence};
use runtime::observe::replay::{Episode, ReplayError};
use serde::{Deserialize, Serialize};

use crate::cli::dataset::DatasetError;
use crate::cli::dataset::episodes::{self, EpisodeFile, StagedDir};
use crate::cli::dataset::experts::Experts;
use crate::cli::dataset::progress::Progress;

/// One expert's adherence over some frames (an episode, or summed over the dataset).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ExpertStats {
    /// Frames with an adherence.
    pub defined: u64,
    /// Frames where it is undefined for both arms.
    pub undefined: u64,
    /// Frames where the seed defines no adherence for the expert's kind.
    pub unmeasured: u64,
    /// Σ adherence over the defined frames (f64, so sums over a dataset stay exact enough).
    pub sum: f64,
    pub max: Option<f32>,
    /// Why the first undefined frame was undefined.
    pub first_undefined: Option<String>,
}

impl ExpertStats {
    fn add(&mut self, a: f32) {
        self.defined += 1;
        self.sum += f64::from(a);
        self.max = Some(self.max.map_or(a, |m| m.max(a)));
    }

    fn undefined(&mut self, t: usize, reason: String) {
        self.undefined += 1;
        if self.first_undefined.is_none() {
            self.first_undefined = Some(format!("frame {t}: {reason}"));
        }
    }

    pub fn merge(&mut self, o: &ExpertStats) {
        self.defined += o.defined;
        self.undefined += o.undefined;
        self.unmeasured += o.unmeasured;
        self.sum += o.sum;
        self.max = match (self.max, o.max) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
        if self.first_undefined.is_none() {
            self.first_undefined.clone_from(&o.first_undefined);
        }
    }
}

/// `OUT/<episode>/episode.json`: written last into the staged directory, so its presence
/// with matching inputs means the episode is complete.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub inputs: serde_json::Value,
    pub episode: String,
    pub file: String,
    pub frames: usize,
    pub experts: Vec<ExpertStats>,
}

/// Why one episode was skipped (its input is unreadable or malformed).
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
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

pub enum Skip {
    Episode(EpisodeError),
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

/// What every episode shares.
pub struct Context<'a> {
    pub rig: &'a RigConfig,
    pub arms: Bimanual,
    pub horizon: Horizon,
    /// The rig's name of each expert's camera.
    pub expert_cameras: Vec<String>,
}

/// τ for one camera at one frame, per arm (`Err`: undefined there, with the reason).
type ArmTraces = [Result<Vec<TracePoint>, String>; 2];

/// Runs the experts over `file` and commits `out/<stem>/` with adherence.npy and
/// episode.json. `progress` comes with this episode's (index, total); `stop_midway` is the
/// test hook (exit half-way through, as a kill would).
pub fn compute(
    ctx: &Context<'_>,
    experts: &mut Experts,
    file: &EpisodeFile,
    out: &Path,
    inputs: serde_json::Value,
    (progress, (index, total)): (&mut Progress, (usize, usize)),
    stop_midway: bool,
) -> Result<EpisodeRecord, Skip> {
    // The cameras this model looks through, each opened once.
    let mut names: Vec<&str> = Vec::new();
    for n in &ctx.expert_cameras {
        if !names.contains(&n.as_str()) {
            names.push(n);
        }
    }
    let slot: Vec<usize> = ctx
        .expert_cameras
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
    let mut frames: Vec<Vec<u8>> = vec![vec![0; h * w * 3]; names.len()];
    let mut adherence_out = vec![f32::NAN; len * n];
    let mut stats = vec![ExpertStats::default(); n];
    let mut traces: Vec<ArmTraces> = Vec::with_capacity(names.len());
    for t in 0..len {
        if stop_at_frame == Some(t) {
            progress.note(&format!(
                "{}: stopping at frame {t} ({} set)",
                file.stem,
                super::STOP_AFTER_ENV
            ));
            std::process::exit(75);
        }
        traces.clear();
        let mut cameras = Vec::with_capacity(names.len());
        for (c, name) in names.iter().enumerate() {
            episode
                .read_frame(c, t, &mut frames[c])
                .map_err(EpisodeError::Replay)?;
            let qpos = |k: usize| episode.qpos(k);
            let camera = ctx
                .rig
                .camera_with(&ctx.arms, name, qpos(t))
                .map_err(|source| EpisodeError::Geometry { t, source })?;
            cameras.push(camera);
            let mut arm_traces: ArmTraces = [Ok(Vec::new()), Ok(Vec::new())];
            for (side, slot) in ArmSide::BOTH.into_iter().zip(arm_traces.iter_mut()) {
                let mut tau = Vec::with_capacity(ctx.horizon.points);
                let r = models::geometry::achieved_trace(
                    ctx.rig,
                    name,
                    side,
                    qpos,
                    len,
                    t,
                    ctx.horizon,
                    &mut tau,
                );
                *slot = match r {
                    Ok(()) => Ok(tau),
                    Err(e) if episodes::frame_local(&e) => Err(format!("τ of {side:?} arm: {e}")),
                    Err(source) => return Err(EpisodeError::Geometry { t, source }.into()),
                };
            }
            traces.push(arm_traces);
        }
        for j in 0..n {
            let c = slot[j];
            let rep = experts.run(j, &frames[c], h, w)?;
            let rep = match rep {
                Ok(rep) => rep,
                Err(e) => {
                    stats[j].undefined(t, e.to_string());
                    continue;
                }
            };
            let (mut best, mut reason, mut unmeasured) = (None::<f32>, String::new(), false);
            for tau in &traces[c] {
                let tau = match tau {
                    Ok(tau) => tau,
                    Err(why) => {
                        reason.clone_from(why);
                        continue;
                    }
                };
                match adherence(&rep, &cameras[c], tau, SEED_LAMBDA_DEPTH) {
                    Ok(Some(a)) => best = Some(best.map_or(a, |b| b.min(a))),
                    Ok(None) => unmeasured = true,
                    Err(e) => reason = e.to_string(),
                }
            }
            match best {
                Some(a) => {
                    adherence_out[t * n + j] = a;
                    stats[j].add(a);
                }
                None if unmeasured => stats[j].unmeasured += 1,
                None => stats[j].undefined(t, reason),
            }
        }
        progress.set_frame(t + 1);
    }
    let record = EpisodeRecord {
        inputs,
        episode: file.stem.clone(),
        file: file.file_name.clone(),
        frames: len,
        experts: stats,
    };
    let staged = StagedDir::create(out, &file.stem)?;
    episodes::write_npy(
        &staged.path().join("adherence.npy"),
        &[len, n],
        &adherence_out,
    )?;
    let json = serde_json::to_value(&record).map_err(|source| DatasetError::Json {
        path: staged.path().join("episode.json"),
        source,
    })?;
    episodes::write_json(&staged.path().join("episode.json"), &json)?;
    staged.commit()?;
    Ok(record)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_add_and_merge_like_one_pass_over_everything() {
        let (mut a, mut b, mut all) = (
            ExpertStats::default(),
            ExpertStats::default(),
            ExpertStats::default(),
        );
        for v in [0.5, 0.25] {
            a.add(v);
            all.add(v);
        }
        b.undefined(7, "behind".into());
        all.undefined(7, "behind".into());
        b.add(0.75);
        all.add(0.75);
        let mut merged = ExpertStats::default();
        merged.merge(&a);
        merged.merge(&b);
        assert_eq!(merged, all);
        assert_eq!(merged.defined, 3);
        assert_eq!(merged.max, Some(0.75));
        assert_eq!(merged.sum, 1.5);
        assert_eq!(merged.first_undefined.as_deref(), Some("frame 7: behind"));
        // An expert with no frames keeps no maximum.
        let mut none = ExpertStats::default();
        none.merge(&ExpertStats::default());
        assert_eq!(none.max, None);
    }
}
