//! The physics child: MuJoCo and gym-aloha in their own Python process
//! (`python/midmoe_world/physics_server.py`, embedded in this crate and run with `python -c`),
//! spoken to over its stdin/stdout with [`wire`](crate::wire) messages. It steps physics on
//! joint-space actuator targets, renders cameras and judges the task with gym-aloha's own
//! reward code; it knows nothing of servos or buses.

use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};

use crate::WorldError;
use crate::task::Task;
use crate::wire::{read_message, write_message};

/// The physics child's source.
pub const PHYSICS_SERVER: &str = include_str!("../../python/midmoe_world/physics_server.py");
/// Actuators of both scenes: per arm six joints and two fingers.
pub const ACTUATORS: usize = 16;
/// The arms' qpos (fingers included) in gym-aloha's order: the first 16 of both scenes.
pub const ARM_QPOS: usize = 16;
/// Physics steps per 50 Hz control step (`opt.timestep` 0.002 s).
pub const STEPS_PER_CONTROL: u32 = 10;
/// The control period the world's tasks are defined at, ns (gym-aloha's DT, 50 Hz).
pub const CONTROL_PERIOD_NS: u64 = 20_000_000;
/// Stderr lines of the child kept for an error message.
const STDERR_TAIL: usize = 30;
/// The interpreter used when neither `--python` nor `MIDMOE_WORLD_PYTHON` names one.
pub const DEFAULT_PYTHON: &str = "target/world-venv/bin/python";

/// What the child reports about itself.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Versions {
    /// mujoco's version.
    pub mujoco: String,
    /// gym-aloha's version.
    pub gym_aloha: String,
    /// SHA-256 over gym-aloha's asset files (names and bytes, sorted by name).
    pub assets_sha256: String,
}

/// Which finger of each arm touches an object.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GripperContacts {
    /// A left-arm finger touches an object (not the table, not an arm).
    pub left: bool,
    /// A right-arm finger touches an object.
    pub right: bool,
}

/// The simulated state after a reset or a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhysicsState {
    /// Simulated time, s.
    pub time: f64,
    /// The arms' joint positions (rad; fingers in m), gym-aloha's order, 16.
    pub qpos: Vec<f64>,
    /// The whole scene's qpos (arms, then the objects' free joints), for a render-only
    /// child to mirror ([`Physics::show`]).
    pub qpos_all: Vec<f64>,
    /// Their velocities (rad/s, m/s), 16.
    pub qvel: Vec<f64>,
    /// Each actuator's force (N·m for the arm joints, N for the fingers), 16.
    pub force: Vec<f64>,
    /// gym-aloha's reward for the scene's task.
    pub reward: u32,
    /// Its maximum.
    pub max_reward: u32,
    /// Free bodies' poses: position then quaternion (w, x, y, z).
    pub objects: BTreeMap<String, [f64; 7]>,
    /// Gripper contacts with objects.
    pub contacts: GripperContacts,
}

/// A camera as MuJoCo placed it for a frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraPose {
    /// The scene's camera name (`top`, `angle`, `left_wrist`, `right_wrist`, …).
    pub name: String,
    /// Vertical field of view, degrees.
    pub fovy_deg: f64,
    /// Position in the world, m (`data.cam_xpos`).
    pub pos: [f64; 3],
    /// Orientation, row-major, camera axes in world coordinates as columns
    /// (`data.cam_xmat`; MuJoCo cameras look along their −z with +y up).
    pub xmat: [f64; 9],
}

/// A body's pose as MuJoCo computes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BodyPose {
    /// Position in the world, m (`data.xpos`).
    pub pos: [f64; 3],
    /// Rotation, row-major (`data.xmat`).
    pub xmat: [f64; 9],
}

#[derive(Deserialize)]
struct PoseReply {
    bodies: BTreeMap<String, BodyPose>,
}

#[derive(Deserialize)]
struct ResetReply {
    state: PhysicsState,
    timestep: f64,
}

#[derive(Deserialize)]
struct RenderReply {
    time: f64,
    cameras: Vec<CameraPose>,
    bytes: usize,
}

/// A rendered frame set.
#[derive(Debug, Clone, PartialEq)]
pub struct Rendered {
    /// Simulated time of the state rendered, s.
    pub time: f64,
    /// Each camera's pose, in the order asked for.
    pub cameras: Vec<CameraPose>,
}

/// The running child.
#[derive(Debug)]
pub struct Physics {
    child: Child,
    stdin: BufWriter<ChildStdin>,
    stdout: BufReader<ChildStdout>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    versions: Versions,
    task: Option<Task>,
    buf: Vec<u8>,
}

/// The interpreter to run the child with: `explicit`, else `MIDMOE_WORLD_PYTHON`, else
/// [`DEFAULT_PYTHON`] where it exists, else `python3`.
pub fn choose_python(explicit: Option<&Path>) -> PathBuf {
    if let Some(p) = explicit {
        return p.to_owned();
    }
    if let Some(p) = std::env::var_os("MIDMOE_WORLD_PYTHON").filter(|p| !p.is_empty()) {
        return p.into();
    }
    if Path::new(DEFAULT_PYTHON).exists() {
        return DEFAULT_PYTHON.into();
    }
    "python3".into()
}

/// Whether `python` imports what the physics child needs (mujoco, gym_aloha, dm_control).
pub fn has_world_packages(python: &Path) -> bool {
    Command::new(python)
        .args(["-c", "import mujoco, gym_aloha, dm_control"])
        .output()
        .is_ok_and(|o| o.status.success())
}

impl Physics {
    /// Starts the child with `python` and checks that it answers.
    pub fn spawn(python: &Path) -> Result<Self, WorldError> {
        let mut child = Command::new(python)
            .arg("-c")
            .arg(PHYSICS_SERVER)
            .env("MUJOCO_GL", "egl")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|source| WorldError::SpawnPhysics {
                python: python.to_owned(),
                source,
            })?;
        let (Some(stdin), Some(stdout), Some(stderr)) =
            (child.stdin.take(), child.stdout.take(), child.stderr.take())
        else {
            return Err(WorldError::Protocol(
                "the physics child has no pipes".into(),
            ));
        };
        let tail = Arc::new(Mutex::new(VecDeque::new()));
        let sink = Arc::clone(&tail);
        std::thread::Builder::new()
            .name("midmoe-world-stderr".into())
            .spawn(move || {
                for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                    let mut t = sink.lock().unwrap_or_else(|e| e.into_inner());
                    if t.len() == STDERR_TAIL {
                        t.pop_front();
                    }
                    t.push_back(line);
                }
            })
            .map_err(WorldError::Io)?;
        let mut physics = Self {
            child,
            stdin: BufWriter::new(stdin),
            stdout: BufReader::new(stdout),
            stderr: tail,
            versions: Versions {
                mujoco: String::new(),
                gym_aloha: String::new(),
                assets_sha256: String::new(),
            },
            task: None,
            buf: Vec::new(),
        };
        physics.versions = physics.call(&serde_json::json!({"op": "hello"}))?;
        Ok(physics)
    }

    /// The child's mujoco and gym-aloha versions and its assets' hash.
    pub fn versions(&self) -> &Versions {
        &self.versions
    }

    /// The task loaded by the last reset.
    pub fn task(&self) -> Option<Task> {
        self.task
    }

    /// Loads `task`'s scene (if not loaded), puts the arms in gym-aloha's START_ARM_POSE and
    /// samples the objects with gym-aloha's own samplers from `seed`. Returns the state and
    /// the physics timestep, s.
    pub fn reset(&mut self, task: Task, seed: u64) -> Result<(PhysicsState, f64), WorldError> {
        let reply: ResetReply = self.call(&serde_json::json!({
            "op": "reset", "task": task.name(), "seed": seed,
        }))?;
        self.task = Some(task);
        check_state(&reply.state)?;
        Ok((reply.state, reply.timestep))
    }

    /// `n` physics steps with the actuators' targets `ctrl`; an actuator whose `on` is false
    /// exerts no force (its servo's torque is off).
    pub fn step(
        &mut self,
        ctrl: &[f64; ACTUATORS],
        on: &[bool; ACTUATORS],
        n: u32,
    ) -> Result<PhysicsState, WorldError> {
        if ctrl.iter().any(|c| !c.is_finite()) {
            return Err(WorldError::Protocol(format!("non-finite target {ctrl:?}")));
        }
        let state: PhysicsState = self.call(&serde_json::json!({
            "op": "step", "ctrl": ctrl, "hold": on, "n": n,
        }))?;
        check_state(&state)?;
        Ok(state)
    }

    /// Renders `cameras` at `height`×`width` into `pixels` (HWC RGB, one camera after the
    /// other).
    pub fn render(
        &mut self,
        height: usize,
        width: usize,
        cameras: &[&str],
        pixels: &mut Vec<u8>,
    ) -> Result<Rendered, WorldError> {
        let reply: RenderReply = self.call(&serde_json::json!({
            "op": "render", "height": height, "width": width, "cameras": cameras,
        }))?;
        let want = height * width * 3 * cameras.len();
        if reply.bytes != want || reply.cameras.len() != cameras.len() {
            return Err(WorldError::Protocol(format!(
                "render reply of {} bytes for {} cameras; expected {want} for {}",
                reply.bytes,
                reply.cameras.len(),
                cameras.len()
            )));
        }
        if !read_message(&mut self.stdout, pixels).map_err(|e| self.died(e))? {
            return Err(self.died(std::io::ErrorKind::UnexpectedEof.into()));
        }
        if pixels.len() != want {
            return Err(WorldError::Protocol(format!(
                "{} frame bytes, expected {want}",
                pixels.len()
            )));
        }
        Ok(Rendered {
            time: reply.time,
            cameras: reply.cameras,
        })
    }

    /// Puts the arms at `qpos` (16, gym-aloha's order, fingers in m) by kinematics alone
    /// and returns the named bodies' poses: an independent source for the arm's geometry.
    pub fn pose(
        &mut self,
        qpos: &[f64; ARM_QPOS],
        bodies: &[&str],
    ) -> Result<BTreeMap<String, BodyPose>, WorldError> {
        let reply: PoseReply = self.call(&serde_json::json!({
            "op": "pose", "qpos": qpos, "bodies": bodies,
        }))?;
        Ok(reply.bodies)
    }

    /// Puts the whole scene at `qpos_all` (from another child's [`PhysicsState`]) at `time`,
    /// by kinematics alone: a render-only child mirrors the stepping one so that rendering
    /// never stops physics.
    pub fn show(&mut self, qpos_all: &[f64], time: f64) -> Result<(), WorldError> {
        #[derive(Deserialize)]
        struct Shown {
            #[allow(dead_code)]
            time: f64,
        }
        let _: Shown = self.call(&serde_json::json!({
            "op": "show", "qpos_all": qpos_all, "time": time,
        }))?;
        Ok(())
    }

    fn call<T: for<'de> Deserialize<'de>>(
        &mut self,
        request: &serde_json::Value,
    ) -> Result<T, WorldError> {
        let bytes = serde_json::to_vec(request).map_err(|e| WorldError::Protocol(e.to_string()))?;
        write_message(&mut self.stdin, &bytes)
            .and_then(|()| self.stdin.flush())
            .map_err(|e| self.died(e))?;
        let mut buf = std::mem::take(&mut self.buf);
        let got = read_message(&mut self.stdout, &mut buf);
        let result = match got {
            Ok(true) => parse_reply(&buf),
            Ok(false) => Err(self.died(std::io::ErrorKind::UnexpectedEof.into())),
            Err(e) => Err(self.died(e)),
        };
        self.buf = buf;
        result
    }

    /// The error for a child that stopped answering: its exit status and last stderr lines.
    fn died(&mut self, error: std::io::Error) -> WorldError {
        // Give the stderr thread a moment to collect the traceback.
        let status = (0..50).find_map(|_| {
            let s = self.child.try_wait().ok().flatten();
            if s.is_none() {
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            s
        });
        std::thread::sleep(std::time::Duration::from_millis(20));
        let tail = self.stderr.lock().unwrap_or_else(|e| e.into_inner());
        WorldError::PhysicsDied {
            status: status.map_or_else(|| format!("still running ({error})"), |s| s.to_string()),
            stderr: tail.iter().cloned().collect::<Vec<_>>().join("\n"),
        }
    }
}

fn parse_reply<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, WorldError> {
    let value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| WorldError::Protocol(e.to_string()))?;
    if let Some(e) = value.get("error").and_then(|e| e.as_str()) {
        return Err(WorldError::Physics(e.to_owned()));
    }
    serde_json::from_value(value).map_err(|e| WorldError::Protocol(e.to_string()))
}

fn check_state(s: &PhysicsState) -> Result<(), WorldError> {
    if s.qpos.len() != ARM_QPOS || s.qvel.len() != ARM_QPOS || s.force.len() != ACTUATORS {
        return Err(WorldError::Protocol(format!(
            "state with {} qpos, {} qvel, {} forces",
            s.qpos.len(),
            s.qvel.len(),
            s.force.len()
        )));
    }
    Ok(())
}

impl Drop for Physics {
    fn drop(&mut self) {
        let bye = serde_json::to_vec(&serde_json::json!({"op": "bye"})).unwrap_or_default();
        let polite = write_message(&mut self.stdin, &bye).and_then(|()| self.stdin.flush());
        let exited = polite.is_ok()
            && (0..100).any(|_| {
                let done = self.child.try_wait().ok().flatten().is_some();
                if !done {
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                done
            });
        if !exited {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
