//! `midmoe relabel`: the seed's stage-1 labels for the motion-centric experts, "purely
//! relabeled from demonstrations and proprioception". For every frame `t` of every episode,
//! every camera of the rig and both arms, the achieved trace τ
//! ([`models::geometry::achieved_trace`]: the end effector at `qpos[min(t + stride·(i+1),
//! T−1)]`, projected into the camera as posed at `t`) written three ways, as float32 .npy:
//!
//! ```text
//! OUT/<episode>/<camera>_<arm>_trace2d.npy      [T, P, 2]  u, v
//! OUT/<episode>/<camera>_<arm>_trace_pose.npy   [T, P, 6]  u, v, qw, qx, qy, qz
//! OUT/<episode>/<camera>_<arm>_trace_depth.npy  [T, P, 3]  u, v, depth (m)
//! OUT/<episode>/labels.json                     frames, horizon, frames without a label
//! OUT/summary.json                              episodes, skipped episodes and why
//! ```
//!
//! `<arm>` is `left` or `right`; P is `--horizon-points` (10). `u, v` are normalised image
//! coordinates (`x/width`, `y/height`; outside [0, 1] when the point leaves the image), the
//! depth is metres along the optical axis, the quaternion (w ≥ 0) is the end effector's
//! orientation in the camera frame — the raw layouts of the trace experts' heads. A frame
//! where any τ point is at or behind the camera (the other arm seen from a wrist camera,
//! say) has no trace in that camera: its row is NaN and `labels.json` counts it.
//!
//! Camera models and arm bases: an episode a simulator recorded (`midmoe demos`: a `/world`
//! group with each camera's intrinsics and per-frame pose and the arm bases) is labelled
//! with its own; any other episode with the rig (`--rig`, default the built-in layout).
//! `labels.json` says which (`camera_models`: `episode` or `rig`).

use std::path::PathBuf;

use crate::{DatasetError, Progress};

/// What `relabel` reads and writes.
#[derive(Debug, Clone)]
pub struct RelabelOptions {
    /// Directory of ALOHA-layout HDF5 episodes (*.hdf5, *.h5).
    pub dataset: PathBuf,
    /// Where to write the labels: one directory per episode.
    pub out: PathBuf,
    /// Rig TOML (arm bases, cameras); `None`: the built-in ALOHA layout at 640×480.
    pub rig: Option<PathBuf>,
    /// Points per trace (at least 1).
    pub horizon_points: usize,
    /// Timesteps between trace points (at least 1).
    pub horizon_stride: usize,
}

/// Relabels every episode of `options.dataset` into `options.out` (see the module), one
/// episode at a time, reporting to `progress`. Fails with [`DatasetError::AllSkipped`]
/// (after writing `summary.json`) when no episode could be read.
pub fn relabel(options: &RelabelOptions, progress: &mut dyn Progress) -> Result<(), DatasetError> {
    imp::run(options, progress)
}

#[cfg(not(feature = "hdf5"))]
mod imp {
    use super::*;

    pub fn run(_: &RelabelOptions, _: &mut dyn Progress) -> Result<(), DatasetError> {
        Err(DatasetError::NeedsHdf5 { command: "relabel" })
    }
}

#[cfg(feature = "hdf5")]
mod imp {
    use std::path::Path;

    use midmoe_episode::Episode;
    use models::geometry::{ArmSide, CameraModels, Horizon, RigConfig, TracePoint, achieved_trace};
    use serde_json::json;

    use super::*;
    use crate::episodes::{self, EpisodeFile, StagedDir};

    /// Why one episode was skipped.
    #[derive(Debug, thiserror::Error)]
    enum EpisodeError {
        #[error(transparent)]
        Replay(#[from] midmoe_episode::ReplayError),
        #[error("frame {t}: {source}")]
        Geometry {
            t: usize,
            #[source]
            source: models::geometry::GeometryError,
        },
        #[error("qpos rows have {got} values, the ALOHA layout needs 14")]
        QposWidth { got: usize },
        #[error("recorded camera models: {0}")]
        Recorded(String),
    }

    /// One (camera, arm) label set of an episode.
    struct Labels {
        camera: String,
        side: ArmSide,
        trace2d: Vec<f32>,
        pose: Vec<f32>,
        depth: Vec<f32>,
        /// Frames whose trace is undefined in this camera (a point behind it).
        undefined: usize,
    }

    pub fn run(args: &RelabelOptions, progress: &mut dyn Progress) -> Result<(), DatasetError> {
        if args.horizon_points == 0 || args.horizon_stride == 0 {
            return Err(DatasetError::Argument(format!(
                "--horizon-points and --horizon-stride must be at least 1, got {} and {}",
                args.horizon_points, args.horizon_stride
            )));
        }
        let horizon = Horizon {
            points: args.horizon_points,
            stride: args.horizon_stride,
        };
        let rig = episodes::load_rig(args.rig.as_deref())?;
        let files = episodes::list(&args.dataset)?;
        episodes::ensure_dir(&args.out)?;
        let (mut done, mut skipped) = (Vec::new(), Vec::new());
        for (i, file) in files.iter().enumerate() {
            match relabel_episode(&rig, horizon, file, &args.out, progress, i, files.len()) {
                Ok(summary) => {
                    progress.done(&format!("{}: relabelled", file.stem));
                    done.push(summary);
                }
                Err(Skip::Episode(e)) => {
                    progress.done(&format!("{}: skipped: {e}", file.file_name));
                    episodes::remove_stale(&args.out, &file.stem)?;
                    skipped.push(json!({"file": file.file_name, "reason": e.to_string()}));
                }
                Err(Skip::Run(e)) => return Err(e),
            }
        }
        let summary = json!({
            "command": "relabel",
            "dataset": args.dataset.display().to_string(),
            "horizon": {"points": horizon.points, "stride": horizon.stride},
            "cameras": rig.cameras.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
            "arms": ["left", "right"],
            "files": {
                "trace2d": "<episode>/<camera>_<arm>_trace2d.npy float32 [T, points, 2]: u, v normalised",
                "trace_pose": "<episode>/<camera>_<arm>_trace_pose.npy float32 [T, points, 6]: u, v, qw, qx, qy, qz (camera frame, w >= 0)",
                "trace_depth": "<episode>/<camera>_<arm>_trace_depth.npy float32 [T, points, 3]: u, v, depth m",
                "undefined": "a frame with a trace point at or behind the camera is NaN",
            },
            "episodes": done,
            "skipped": skipped,
        });
        episodes::write_json(&args.out.join("summary.json"), &summary)?;
        if done.is_empty() {
            return Err(DatasetError::AllSkipped {
                skipped: skipped.len(),
            });
        }
        Ok(())
    }

    enum Skip {
        /// This episode cannot be read: skip it.
        Episode(EpisodeError),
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

    fn relabel_episode(
        rig: &RigConfig,
        horizon: Horizon,
        file: &EpisodeFile,
        out: &Path,
        progress: &mut dyn Progress,
        index: usize,
        total: usize,
    ) -> Result<serde_json::Value, Skip> {
        // Only qpos is needed, but opening validates the whole layout (and reads the last
        // frame of every camera, which catches a truncated copy).
        let cameras: Vec<&str> = rig.cameras.iter().map(|c| c.name.as_str()).collect();
        let episode = Episode::open_with_cameras(&file.path, &cameras)
            .map_err(|e| Skip::Episode(e.into()))?;
        if episode.dim() != 14 {
            return Err(EpisodeError::QposWidth { got: episode.dim() }.into());
        }
        // A simulator's episode carries its exact camera models and arm bases: they win
        // over the hand-edited rig.
        let recorded = episodes::recorded_cameras(&file.path, &cameras)
            .map_err(|e| Skip::Episode(EpisodeError::Recorded(e)))?;
        let models: CameraModels<'_> = match &recorded {
            Some(r) => r.into(),
            None => rig.into(),
        };
        let len = episode.len();
        progress.start(index, total, &file.stem, len * cameras.len() * 2);
        let mut sets = Vec::new();
        let mut tau: Vec<TracePoint> = Vec::with_capacity(horizon.points);
        let p = horizon.points;
        for camera in &cameras {
            for side in ArmSide::BOTH {
                let mut l = Labels {
                    camera: (*camera).to_owned(),
                    side,
                    trace2d: vec![f32::NAN; len * p * 2],
                    pose: vec![f32::NAN; len * p * 6],
                    depth: vec![f32::NAN; len * p * 3],
                    undefined: 0,
                };
                for t in 0..len {
                    let qpos = |k: usize| episode.qpos(k);
                    match achieved_trace(models, camera, side, qpos, len, t, horizon, &mut tau) {
                        Ok(()) => fill(&mut l, t, p, &tau),
                        Err(e) if e.is_frame_local() => l.undefined += 1,
                        Err(source) => return Err(EpisodeError::Geometry { t, source }.into()),
                    }
                }
                progress.set_step((sets.len() + 1) * len);
                sets.push(l);
            }
        }
        let staged = StagedDir::create(out, &file.stem)?;
        let mut undefined = serde_json::Map::new();
        for l in &sets {
            let base = format!("{}_{}", l.camera, side_name(l.side));
            let dir = staged.path();
            episodes::write_npy(
                &dir.join(format!("{base}_trace2d.npy")),
                &[len, p, 2],
                &l.trace2d,
            )?;
            episodes::write_npy(
                &dir.join(format!("{base}_trace_pose.npy")),
                &[len, p, 6],
                &l.pose,
            )?;
            episodes::write_npy(
                &dir.join(format!("{base}_trace_depth.npy")),
                &[len, p, 3],
                &l.depth,
            )?;
            undefined.insert(base, json!(l.undefined));
        }
        let labels = json!({
            "episode": file.stem,
            "file": file.file_name,
            "frames": len,
            "horizon": {"points": horizon.points, "stride": horizon.stride},
            "camera_models": if models.is_recorded() { "episode" } else { "rig" },
            "undefined_frames": undefined,
        });
        episodes::write_json(&staged.path().join("labels.json"), &labels)?;
        staged.commit()?;
        Ok(labels)
    }

    fn fill(l: &mut Labels, t: usize, p: usize, tau: &[TracePoint]) {
        for (i, point) in tau.iter().enumerate() {
            let (u, v, d) = (point.uv.x, point.uv.y, point.depth);
            // One rotation, two quaternions: keep the one with w ≥ 0 so labels are stable.
            let q = if point.rotation.w < 0.0 {
                -point.rotation
            } else {
                point.rotation
            };
            let k = t * p + i;
            l.trace2d[k * 2..k * 2 + 2].copy_from_slice(&[u, v]);
            l.pose[k * 6..k * 6 + 6].copy_from_slice(&[u, v, q.w, q.x, q.y, q.z]);
            l.depth[k * 3..k * 3 + 3].copy_from_slice(&[u, v, d]);
        }
    }

    fn side_name(side: ArmSide) -> &'static str {
        match side {
            ArmSide::Left => "left",
            ArmSide::Right => "right",
        }
    }
}
