//! Scripted demonstrations recorded as ALOHA HDF5 episodes, with what stage-1 relabelling
//! needs from a simulator: camera poses and intrinsics, object poses, the objects'
//! ground-truth 2D boxes in every camera and the grippers' contacts.
//!
//! The layout, its time and pixel conventions (root attributes too) and the writer are
//! `midmoe_episode`'s, the one place every reader of these files also takes them from.
//!
//! The demonstration is played twice: once physics only, to learn whether it succeeds (a
//! failed one is neither rendered nor written), then again from the same reset with the same
//! commands, rendering every step; the second pass must retrace the first (MuJoCo is
//! deterministic), or recording stops with an error. The file is written as
//! `<out>.partial` and renamed to `<out>` only once complete.

use std::path::{Path, PathBuf};
use std::time::Instant;

use midmoe_episode::{Attributes, CameraSeries, EpisodeWriter, WorldSeries};
use nalgebra::Isometry3;

use crate::WorldError;
use crate::cameras::{cuboid_box, intrinsics, scene_cameras};
use crate::physics::{ACTUATORS, CameraPose, Physics, PhysicsState, STEPS_PER_CONTROL};
use crate::plant::ArmPlant;
use crate::scripted::{left_base, right_base, rollout};
use crate::task::Task;

/// How close in front of a camera the boxes cut the objects, m. Not the renderer's near
/// plane (MuJoCo's `znear`, which the physics child does not report): a box is the geometric
/// truth of where the object lies in the view.
pub const BOX_NEAR_M: f64 = 1e-3;

/// How far the second pass may drift from the first before recording is refused, rad or m.
const RETRACE_TOLERANCE: f64 = 1e-9;

/// What [`record_demo`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSummary {
    /// The task.
    pub task: Task,
    /// The seed.
    pub seed: u64,
    /// Whether the whole demonstration reached the task's success reward.
    pub success: bool,
    /// The highest reward of the whole demonstration.
    pub max_reward: u32,
    /// Control steps of the whole demonstration.
    pub demo_steps: usize,
    /// Time steps written (0 when nothing was).
    pub recorded_steps: usize,
    /// Whether fewer steps than the demonstration's were written (`max_steps`).
    pub truncated: bool,
    /// The episode written; `None` when the demonstration failed.
    pub path: Option<PathBuf>,
    /// Wall time of the physics-only pass, s.
    pub rollout_seconds: f64,
    /// Wall time of the recording pass (replaying, rendering, writing), s; 0 when nothing
    /// was recorded.
    pub record_seconds: f64,
}

/// The box-shaped objects whose ground-truth 2D boxes are recorded: (body, half extents, m).
fn boxed_objects(task: Task) -> &'static [(&'static str, [f64; 3])] {
    match task {
        // gym-aloha's red cube: geom `red_box`, size 0.02 0.02 0.02, centred on body `box`.
        Task::Lift | Task::TransferCube => &[("box", [0.02, 0.02, 0.02])],
        Task::Insertion => &[],
    }
}

/// Plays `task`'s scripted demonstration for `seed` and, if it succeeds, records it as an
/// ALOHA HDF5 episode at `out` with frames of `size` = (height, width) from the four cameras
/// (see the module documentation for the layout and conventions). `max_steps` writes only
/// the first steps (for quick checks; the root attribute `truncated` says so). A failed
/// demonstration writes nothing and says so in the summary. An existing file at `out` is
/// replaced once the new one is complete.
#[allow(clippy::too_many_arguments)]
pub fn record_demo(
    physics: &mut Physics,
    plants: &[ArmPlant; 2],
    task: Task,
    seed: u64,
    limits: [(f64, f64); 6],
    size: (usize, usize),
    out: &Path,
    max_steps: Option<usize>,
) -> Result<DemoSummary, WorldError> {
    let (height, width) = size;
    if height == 0 || width == 0 {
        return Err(WorldError::Protocol(format!(
            "frames of {height}x{width} pixels asked for"
        )));
    }
    if max_steps == Some(0) {
        return Err(WorldError::Protocol(
            "max_steps 0: an episode needs a time step".into(),
        ));
    }
    let partial = partial_path(out)?;
    // Fail before the demonstration runs, not after.
    let dir = match out.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        return Err(WorldError::File {
            what: format!(
                "cannot record {}: {} is not a directory",
                out.display(),
                dir.display()
            ),
            source: std::io::ErrorKind::NotFound.into(),
        });
    }

    let started = Instant::now();
    let mut ctrls: Vec<[f64; ACTUATORS]> = Vec::new();
    let mut qposes: Vec<Vec<f64>> = Vec::new();
    let r = rollout(physics, plants, task, seed, limits, |ctrl, s| {
        ctrls.push(*ctrl);
        qposes.push(s.qpos.clone());
    })?;
    let rollout_seconds = started.elapsed().as_secs_f64();
    let mut summary = DemoSummary {
        task,
        seed,
        success: r.success,
        max_reward: r.max_reward,
        demo_steps: r.steps,
        recorded_steps: 0,
        truncated: false,
        path: None,
        rollout_seconds,
        record_seconds: 0.0,
    };
    if !r.success || ctrls.is_empty() {
        return Ok(summary);
    }
    let steps = max_steps.map_or(ctrls.len(), |m| m.min(ctrls.len()));
    let truncated = steps < ctrls.len();

    let started = Instant::now();
    let recorder = Recorder {
        plants,
        task,
        seed,
        height,
        width,
        ctrls: &ctrls[..steps],
        qposes: &qposes,
        truncated,
        demo_steps: r.steps,
    };
    // Removes the partial file on every way out but the rename, panics included.
    let guard = RemovePartial(&partial);
    recorder.write(physics, &partial)?;
    std::fs::rename(&partial, out).map_err(|source| WorldError::File {
        what: format!("cannot rename {} to {}", partial.display(), out.display()),
        source,
    })?;
    std::mem::forget(guard);
    summary.record_seconds = started.elapsed().as_secs_f64();
    summary.recorded_steps = steps;
    summary.truncated = truncated;
    summary.path = Some(out.to_owned());
    Ok(summary)
}

/// Deletes a partial episode when dropped.
struct RemovePartial<'a>(&'a Path);

impl Drop for RemovePartial<'_> {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(self.0);
    }
}

/// `<out>.partial`, next to `out`.
fn partial_path(out: &Path) -> Result<PathBuf, WorldError> {
    let Some(name) = out.file_name() else {
        return Err(WorldError::File {
            what: format!("cannot record to {}: no file name", out.display()),
            source: std::io::ErrorKind::InvalidInput.into(),
        });
    };
    let mut partial = name.to_owned();
    partial.push(".partial");
    Ok(out.with_file_name(partial))
}

/// One recording pass: the inputs that do not change while it runs.
struct Recorder<'a> {
    plants: &'a [ArmPlant; 2],
    task: Task,
    seed: u64,
    height: usize,
    width: usize,
    /// The actions to record, one per time step.
    ctrls: &'a [[f64; ACTUATORS]],
    /// The first pass's arm qpos after each action, to check the replay against.
    qposes: &'a [Vec<f64>],
    truncated: bool,
    demo_steps: usize,
}

/// Per-step series kept in memory until the end (small next to the frames, which are
/// written as they come). The per-camera series hold one entry per camera of the rig, in
/// its order.
struct Series {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    action: Vec<f64>,
    /// Per camera: positions (3 a step) and xmats (9 a step).
    cam_pos: Vec<Vec<f64>>,
    cam_xmat: Vec<Vec<f64>>,
    /// Per camera: the OpenCV pose (7 a step), as `models::geometry` reads it.
    cam_opencv: Vec<Vec<f64>>,
    fovy: Vec<f64>,
    /// Per object (the reset state's bodies, in its order): 7 a step.
    objects: Vec<(String, Vec<f64>)>,
    /// Per camera: 4 a step.
    boxes: Vec<Vec<f64>>,
    contacts: Vec<u8>,
}

impl Recorder<'_> {
    fn write(&self, physics: &mut Physics, path: &Path) -> Result<(), WorldError> {
        let (h, w) = (self.height, self.width);
        let t_len = self.ctrls.len();
        // The scripted demonstrations are gym-aloha's scene's: the aloha-sim rig's cameras.
        let rig_cameras = scene_cameras(midmoe_rig::Rig::aloha_sim())?;
        let n = rig_cameras.len();
        let names: Vec<&str> = rig_cameras.iter().map(|c| c.name.as_str()).collect();
        let writer = EpisodeWriter::create(path, &names, t_len, h, w)?;

        let scene: Vec<&str> = rig_cameras.iter().map(|c| c.scene.as_str()).collect();
        let (mut state, _) = physics.reset(self.task, self.seed)?;
        let mut series = Series {
            qpos: Vec::new(),
            qvel: Vec::new(),
            action: Vec::new(),
            cam_pos: vec![Vec::new(); n],
            cam_xmat: vec![Vec::new(); n],
            cam_opencv: vec![Vec::new(); n],
            fovy: vec![0.0; n],
            objects: state
                .objects
                .keys()
                .map(|k| (k.clone(), Vec::with_capacity(7 * t_len)))
                .collect(),
            boxes: vec![Vec::new(); n],
            contacts: Vec::new(),
        };
        let boxed = boxed_objects(self.task);
        let mut pixels = Vec::with_capacity(n * h * w * 3);
        let frame = h * w * 3;
        for (t, ctrl) in self.ctrls.iter().enumerate() {
            let rendered = physics.render(h, w, &scene, &mut pixels)?;
            for c in 0..n {
                let rgb = pixels.get(c * frame..(c + 1) * frame).ok_or_else(|| {
                    WorldError::Protocol(format!("{} bytes rendered for {n} frames", pixels.len()))
                })?;
                writer.write_frame(c, t, rgb)?;
            }
            self.observe(&mut series, &state, &rendered.cameras, boxed, ctrl)?;
            if t + 1 < t_len {
                state = physics.step(ctrl, &[true; ACTUATORS], STEPS_PER_CONTROL)?;
                self.check_retrace(t, &state)?;
            }
        }
        let s = &series;
        let cameras: Vec<CameraSeries<'_>> = (0..n)
            .map(|c| CameraSeries {
                position: &s.cam_pos[c],
                xmat: &s.cam_xmat[c],
                world_from_camera: &s.cam_opencv[c],
                intrinsics: intrinsics(s.fovy[c], h, w),
                fovy_deg: s.fovy[c],
                boxes: &s.boxes[c],
            })
            .collect();
        let world = WorldSeries {
            qpos: &s.qpos,
            qvel: &s.qvel,
            action: &s.action,
            cameras: &cameras,
            boxed_object: boxed_objects(self.task).first().map(|(body, _)| *body),
            arm_bases: [pose7(&left_base()), pose7(&right_base())],
            objects: &s.objects,
            contacts: &s.contacts,
        };
        let v = physics.versions();
        let attributes = Attributes {
            task: self.task.name(),
            seed: self.seed,
            truncated: self.truncated,
            demo_steps: self.demo_steps as u64,
            control_period_s: crate::physics::CONTROL_PERIOD_NS as f64 * 1e-9,
            mujoco: &v.mujoco,
            gym_aloha: &v.gym_aloha,
            assets_sha256: &v.assets_sha256,
        };
        writer.finish(&world, &attributes)?;
        Ok(())
    }

    /// Appends observation t (the state before action t) and action t.
    fn observe(
        &self,
        s: &mut Series,
        state: &PhysicsState,
        cameras: &[CameraPose],
        boxed: &[(&str, [f64; 3])],
        ctrl: &[f64; ACTUATORS],
    ) -> Result<(), WorldError> {
        for plant in self.plants {
            s.qpos.extend(plant.measured(&state.qpos));
            // gym-aloha normalises the finger's velocity by the finger's travel: the linear
            // part of the position normalisation.
            let mut v = plant.measured(&state.qvel);
            v[6] -= plant.gripper().finger.finger_to_normalized(0.0);
            s.qvel.extend(v);
            s.action.extend(plant.commanded(ctrl));
        }
        if cameras.len() != s.cam_pos.len() {
            return Err(WorldError::Protocol(format!(
                "{} camera poses for {} cameras",
                cameras.len(),
                s.cam_pos.len()
            )));
        }
        for (c, pose) in cameras.iter().enumerate() {
            s.cam_pos[c].extend(pose.pos);
            s.cam_xmat[c].extend(pose.xmat);
            let opencv = crate::cameras::pinhole(pose, self.height, self.width);
            s.cam_opencv[c].extend(pose7(&opencv.world_from_camera));
            s.fovy[c] = pose.fovy_deg;
            // One boxed object per task for now: the dataset is [T, 4].
            let b = boxed.first().and_then(|(body, half)| {
                let p = state.objects.get(*body)?;
                cuboid_box(
                    pose,
                    self.height,
                    self.width,
                    [p[0], p[1], p[2]],
                    [p[3], p[4], p[5], p[6]],
                    *half,
                    BOX_NEAR_M,
                )
            });
            s.boxes[c].extend(b.unwrap_or([f64::NAN; 4]));
        }
        for (body, poses) in &mut s.objects {
            let p = state.objects.get(body).ok_or_else(|| {
                WorldError::Protocol(format!("object {body:?} vanished from the state"))
            })?;
            poses.extend(p);
        }
        s.contacts.extend([
            u8::from(state.contacts.left),
            u8::from(state.contacts.right),
        ]);
        Ok(())
    }

    /// The replay must retrace the physics-only pass it was judged on.
    fn check_retrace(&self, t: usize, state: &PhysicsState) -> Result<(), WorldError> {
        let first = self.qposes.get(t).map_or(&[][..], Vec::as_slice);
        let drift = first
            .iter()
            .zip(&state.qpos)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, |m: f64, d| if d > m || d.is_nan() { d } else { m });
        if first.len() != state.qpos.len() || drift.is_nan() || drift > RETRACE_TOLERANCE {
            return Err(WorldError::Physics(format!(
                "the recording pass left the judged demonstration after step {t} (qpos drift \
                 {drift:e}): the physics is not deterministic across resets"
            )));
        }
        Ok(())
    }
}

/// Position, then quaternion (w, x, y, z).
fn pose7(p: &Isometry3<f64>) -> [f64; 7] {
    let t = p.translation.vector;
    let q = p.rotation;
    [t.x, t.y, t.z, q.w, q.i, q.j, q.k]
}
