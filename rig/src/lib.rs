//! One robot description per rig: the arms (and the arm each is, in firmware_bridge's arm
//! format), their bases, the cameras and which arm carries each, the control rate, the
//! safety layer's per-tick step bound, the episode time limits per task and, on a simulated
//! rig, the scene's gripper fingers.
//!
//! Each rig is a TOML file in this directory (`aloha-sim.toml`: gym-aloha's scene as the
//! world simulates it; `aloha-bench.toml`: the real ALOHA bench), compiled in by name and
//! overridable by a path ([`Rig::load`]). The Rust crates read it from here, the Python side
//! from the same files (`python/midmoe_rig.py`). Another rig is another file.
//!
//! This crate checks what it owns; the `[arm]` table is firmware_bridge's to parse and
//! validate (`ArmDescription::from_rig`), the cameras' `geometry` models'.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::LazyLock;

use serde::Deserialize;

/// The rig the simulated world is (and the default of the world's commands).
pub const ALOHA_SIM: &str = "aloha-sim";
/// The real ALOHA bench.
pub const ALOHA_BENCH: &str = "aloha-bench";

/// The compiled-in rigs: (name, file text).
pub const BUILT_IN: [(&str, &str); 2] = [
    (ALOHA_SIM, include_str!("../aloha-sim.toml")),
    (ALOHA_BENCH, include_str!("../aloha-bench.toml")),
];

/// Where a rig's description came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RigSource {
    /// A compiled-in file, by name.
    BuiltIn(&'static str),
    /// A file given by path.
    File(PathBuf),
}

impl fmt::Display for RigSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RigSource::BuiltIn(name) => write!(f, "{name} (built in)"),
            RigSource::File(path) => write!(f, "{}", path.display()),
        }
    }
}

/// A rotation about the world's z, as the file gives it (kept as written so that a
/// consumer that wants degrees gets the file's number, not a round trip).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Yaw {
    /// Radians.
    Radians(f64),
    /// Degrees.
    Degrees(f64),
}

impl Yaw {
    /// The rotation in radians.
    pub fn radians(self) -> f64 {
        match self {
            Yaw::Radians(r) => r,
            Yaw::Degrees(d) => d.to_radians(),
        }
    }
}

/// An arm's base in the world: a position and a rotation about z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Base {
    /// World position of the base frame's origin, m.
    pub position: [f64; 3],
    /// Rotation about world z (0: the arm reaches along +x).
    pub yaw: Yaw,
}

/// One arm of the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct RigArm {
    /// Its name ("left", "right"), unique in the rig.
    pub name: String,
    /// Where it stands.
    pub base: Base,
}

/// What carries a camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CarriedBy {
    /// Fixed in the world.
    World,
    /// The gripper of the arm with this index in [`Rig::arms`].
    Arm(usize),
}

/// One camera of the rig.
#[derive(Debug, Clone, PartialEq)]
pub struct RigCamera {
    /// Its name (ALOHA's: `cam_high`, …), unique in the rig.
    pub name: String,
    /// The world, or the arm whose gripper carries it.
    pub carried_by: CarriedBy,
    /// The simulated scene's camera rendered under this name (the simulated rig).
    pub scene: Option<String>,
    /// models::geometry's camera (intrinsics and pose) without `name` and `mount`.
    pub geometry: Option<toml::Table>,
}

/// The safety layer's per-tick bound on each command's change.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepBound {
    /// A joint's, degrees.
    pub joint_deg: f32,
    /// The gripper's, normalised units (0 closed … 1 open).
    pub gripper: f32,
}

/// A simulated rig's gripper fingers: the normalised gripper (0 closed … 1 open) ⇄ the left
/// finger's slide position (the right finger is its negative).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Finger {
    /// Finger position at normalised 0 (closed), m.
    pub closed_m: f64,
    /// Finger position at normalised 1 (open), m.
    pub open_m: f64,
}

/// A validated rig description.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    name: String,
    source: RigSource,
    text: String,
    control_rate_hz: f64,
    step_bound: StepBound,
    episode_steps: BTreeMap<String, u32>,
    finger: Option<Finger>,
    joints_per_arm: usize,
    arms: Vec<RigArm>,
    cameras: Vec<RigCamera>,
}

impl Rig {
    /// The compiled-in rig `name` ([`ALOHA_SIM`], [`ALOHA_BENCH`]).
    pub fn built_in(name: &str) -> Result<Self, RigError> {
        let (name, text) = BUILT_IN
            .into_iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| RigError::UnknownRig {
                name: name.to_owned(),
            })?;
        Self::from_toml_str(text, RigSource::BuiltIn(name))
    }

    /// `aloha-sim`, compiled in, parsed once (a test parses every built-in rig).
    pub fn aloha_sim() -> &'static Self {
        static RIG: LazyLock<Rig> = LazyLock::new(|| {
            Rig::built_in(ALOHA_SIM).expect("the compiled-in aloha-sim rig is valid (tested)")
        });
        &RIG
    }

    /// `aloha-bench`, compiled in, parsed once.
    pub fn aloha_bench() -> &'static Self {
        static RIG: LazyLock<Rig> = LazyLock::new(|| {
            Rig::built_in(ALOHA_BENCH).expect("the compiled-in aloha-bench rig is valid (tested)")
        });
        &RIG
    }

    /// A built-in rig by name, or else the file at `spec` (a `--rig NAME|FILE` argument).
    pub fn load(spec: &str) -> Result<Self, RigError> {
        if BUILT_IN.iter().any(|(n, _)| *n == spec) {
            return Self::built_in(spec);
        }
        if !spec.contains('/') && !spec.ends_with(".toml") {
            return Err(RigError::UnknownRig {
                name: spec.to_owned(),
            });
        }
        Self::from_path(spec)
    }

    /// Reads, parses and validates a rig file.
    pub fn from_path(path: impl AsRef<Path>) -> Result<Self, RigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| RigError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_str(&text, RigSource::File(path.to_owned()))
    }

    /// Parses and validates a rig's text.
    pub fn from_toml_str(text: &str, source: RigSource) -> Result<Self, RigError> {
        let file: RigFile = toml::from_str(text).map_err(|e| RigError::Toml {
            source_name: source.to_string(),
            message: e.to_string(),
        })?;
        file.into_rig(text, source)
    }

    /// The rig's name, from its file.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Where it was read from.
    pub fn source(&self) -> &RigSource {
        &self.source
    }

    /// The file's text (firmware_bridge parses its `[arm]` table, with positions).
    pub fn text(&self) -> &str {
        &self.text
    }

    /// Control rate, Hz.
    pub fn control_rate_hz(&self) -> f64 {
        self.control_rate_hz
    }

    /// The per-tick step bound.
    pub fn step_bound(&self) -> StepBound {
        self.step_bound
    }

    /// Episode time limits per task name, control ticks.
    pub fn episode_steps(&self) -> &BTreeMap<String, u32> {
        &self.episode_steps
    }

    /// The time limit of `task`, control ticks.
    pub fn episode_steps_of(&self, task: &str) -> Result<u32, RigError> {
        self.episode_steps
            .get(task)
            .copied()
            .ok_or_else(|| RigError::NoTimeLimit {
                rig: self.name.clone(),
                task: task.to_owned(),
            })
    }

    /// The simulated scene's fingers (a simulated rig's; `None` on a real one).
    pub fn finger(&self) -> Option<Finger> {
        self.finger
    }

    /// The width of the policy's joint vector: each arm's joints (the `[arm]` table's), arm
    /// after arm.
    pub fn joint_vector_width(&self) -> usize {
        self.arms.len() * self.joints_per_arm
    }

    /// The arms in the policy's order.
    pub fn arms(&self) -> &[RigArm] {
        &self.arms
    }

    /// The arm named `name`.
    pub fn arm(&self, name: &str) -> Result<&RigArm, RigError> {
        self.arms
            .iter()
            .find(|a| a.name == name)
            .ok_or_else(|| RigError::UnknownArm {
                rig: self.name.clone(),
                arm: name.to_owned(),
            })
    }

    /// The cameras in the policy's order.
    pub fn cameras(&self) -> &[RigCamera] {
        &self.cameras
    }

    /// The cameras' names in the policy's order.
    pub fn camera_names(&self) -> Vec<&str> {
        self.cameras.iter().map(|c| c.name.as_str()).collect()
    }

    /// One line for a command's start-up: which rig, from where.
    pub fn describe(&self) -> String {
        match &self.source {
            RigSource::BuiltIn(_) => format!("rig {} (built in)", self.name),
            RigSource::File(path) => format!("rig {} ({})", self.name, path.display()),
        }
    }
}

/// Why a rig cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    /// No compiled-in rig has this name (and it does not look like a path).
    #[error(
        "unknown rig {name:?}: expected aloha-sim, aloha-bench or a path to a rig file (.toml)"
    )]
    UnknownRig {
        /// The name given.
        name: String,
    },
    /// The file cannot be read.
    #[error("cannot read rig description {path}", path = path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The TOML does not parse or does not have the rig's shape (the message names the line).
    #[error("malformed rig description {source_name}: {message}")]
    Toml {
        /// Where it came from.
        source_name: String,
        /// The toml crate's message.
        message: String,
    },
    /// A value the rig cannot run with.
    #[error("rig {rig}: {what}")]
    Invalid {
        /// The rig's name.
        rig: String,
        /// What is wrong.
        what: String,
    },
    /// The rig gives no time limit for the task.
    #[error("rig {rig} has no episode time limit for task {task:?}")]
    NoTimeLimit {
        /// The rig's name.
        rig: String,
        /// The task asked for.
        task: String,
    },
    /// The rig has no arm of that name.
    #[error("rig {rig} has no arm {arm:?}")]
    UnknownArm {
        /// The rig's name.
        rig: String,
        /// The arm asked for.
        arm: String,
    },
}

// -----------------------------------------------------------------------------------------
// The file format.
// -----------------------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RigFile {
    name: String,
    control_rate_hz: f64,
    step_bound: StepBoundFile,
    episode_steps: BTreeMap<String, u32>,
    finger: Option<FingerFile>,
    arms: Vec<ArmFile>,
    cameras: Vec<CameraFile>,
    /// firmware_bridge's to read (this crate counts its joints only).
    arm: toml::Table,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FingerFile {
    closed_m: f64,
    open_m: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StepBoundFile {
    joint_deg: f32,
    gripper: f32,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ArmFile {
    name: String,
    base: BaseFile,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct BaseFile {
    position: [f64; 3],
    yaw_rad: Option<f64>,
    yaw_deg: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    name: String,
    carried_by: String,
    scene: Option<String>,
    geometry: Option<toml::Table>,
}

impl RigFile {
    fn into_rig(self, text: &str, source: RigSource) -> Result<Rig, RigError> {
        let name = self.name;
        let invalid = |what: String| RigError::Invalid {
            rig: name.clone(),
            what,
        };
        if !(self.control_rate_hz.is_finite() && self.control_rate_hz > 0.0) {
            return Err(invalid(format!(
                "control_rate_hz {} must be positive and finite",
                self.control_rate_hz
            )));
        }
        let b = &self.step_bound;
        for (what, v) in [("joint_deg", b.joint_deg), ("gripper", b.gripper)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(format!(
                    "step_bound.{what} {v} must be positive and finite"
                )));
            }
        }
        if let Some((task, _)) = self.episode_steps.iter().find(|(_, s)| **s == 0) {
            return Err(invalid(format!("episode_steps.{task} must be at least 1")));
        }
        if let Some(f) = &self.finger {
            let finite = f.closed_m.is_finite() && f.open_m.is_finite();
            if !finite || f.closed_m == f.open_m {
                return Err(invalid(format!(
                    "finger closed_m {} and open_m {} must be finite and differ",
                    f.closed_m, f.open_m
                )));
            }
        }
        let joints_per_arm = match self.arm.get("joint") {
            Some(toml::Value::Array(joints)) if !joints.is_empty() => joints.len(),
            _ => return Err(invalid("the [arm] table lists no [[arm.joint]]".to_owned())),
        };
        if self.arms.is_empty() {
            return Err(invalid("no arms".to_owned()));
        }
        let mut arms: Vec<RigArm> = Vec::with_capacity(self.arms.len());
        for arm in self.arms {
            if arm.name.is_empty() || arms.iter().any(|a| a.name == arm.name) {
                return Err(invalid(format!(
                    "arm name {:?} is empty or listed twice",
                    arm.name
                )));
            }
            let yaw = match (arm.base.yaw_rad, arm.base.yaw_deg) {
                (Some(r), None) => Yaw::Radians(r),
                (None, Some(d)) => Yaw::Degrees(d),
                _ => {
                    return Err(invalid(format!(
                        "arm {:?}: the base takes one of yaw_rad or yaw_deg",
                        arm.name
                    )));
                }
            };
            let finite =
                arm.base.position.iter().all(|c| c.is_finite()) && yaw.radians().is_finite();
            if !finite {
                return Err(invalid(format!("arm {:?}: non-finite base", arm.name)));
            }
            arms.push(RigArm {
                name: arm.name,
                base: Base {
                    position: arm.base.position,
                    yaw,
                },
            });
        }
        let mut cameras: Vec<RigCamera> = Vec::with_capacity(self.cameras.len());
        for camera in self.cameras {
            if camera.name.is_empty() || cameras.iter().any(|c| c.name == camera.name) {
                return Err(invalid(format!(
                    "camera name {:?} is empty or listed twice",
                    camera.name
                )));
            }
            let carried_by = if camera.carried_by == "world" {
                CarriedBy::World
            } else {
                let arm = arms
                    .iter()
                    .position(|a| a.name == camera.carried_by)
                    .ok_or_else(|| {
                        invalid(format!(
                            "camera {:?} is carried by {:?}: neither \"world\" nor an arm",
                            camera.name, camera.carried_by
                        ))
                    })?;
                CarriedBy::Arm(arm)
            };
            cameras.push(RigCamera {
                name: camera.name,
                carried_by,
                scene: camera.scene,
                geometry: camera.geometry,
            });
        }
        Ok(Rig {
            name,
            source,
            text: text.to_owned(),
            control_rate_hz: self.control_rate_hz,
            step_bound: StepBound {
                joint_deg: self.step_bound.joint_deg,
                gripper: self.step_bound.gripper,
            },
            episode_steps: self.episode_steps,
            finger: self.finger.map(|f| Finger {
                closed_m: f.closed_m,
                open_m: f.open_m,
            }),
            joints_per_arm,
            arms,
            cameras,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_built_in_rig_parses_under_its_own_name() {
        for (name, _) in BUILT_IN {
            let rig = Rig::built_in(name).unwrap();
            assert_eq!(rig.name(), name);
            assert_eq!(rig.source(), &RigSource::BuiltIn(name));
            assert_eq!(Rig::load(name).unwrap(), rig);
        }
    }

    #[test]
    // 3.1416: the scene's own number, not π.
    #[allow(clippy::approx_constant)]
    fn the_simulated_rig_holds_gym_aloha_s_numbers() {
        let rig = Rig::aloha_sim();
        assert_eq!(rig.control_rate_hz(), 50.0);
        assert_eq!(rig.step_bound().joint_deg, 5.0);
        assert_eq!(rig.step_bound().gripper, 0.1_f32);
        for task in ["lift", "transfer_cube", "insertion"] {
            assert_eq!(rig.episode_steps_of(task).unwrap(), 400);
        }
        assert!(matches!(
            rig.episode_steps_of("stack"),
            Err(RigError::NoTimeLimit { .. })
        ));
        assert_eq!(
            rig.finger(),
            Some(Finger {
                closed_m: 0.01844,
                open_m: 0.058
            })
        );
        assert_eq!(rig.joint_vector_width(), 14);
        let right = rig.arm("right").unwrap().base;
        assert_eq!(right.position, [0.469, 0.5, 0.0]);
        assert_eq!(right.yaw, Yaw::Radians(3.1416));
        assert_eq!(
            rig.camera_names(),
            ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"]
        );
        let carried: Vec<_> = rig.cameras().iter().map(|c| c.carried_by.clone()).collect();
        assert_eq!(
            carried,
            [
                CarriedBy::World,
                CarriedBy::World,
                CarriedBy::Arm(0),
                CarriedBy::Arm(1)
            ]
        );
    }

    #[test]
    fn the_bench_keeps_its_degrees_and_its_cameras_geometry() {
        let rig = Rig::aloha_bench();
        assert_eq!(rig.arm("right").unwrap().base.yaw, Yaw::Degrees(180.0));
        assert_eq!(rig.arm("left").unwrap().base.position, [-0.35, 0.0, 0.0]);
        assert!(rig.episode_steps().is_empty());
        assert_eq!(rig.finger(), None);
        assert_eq!(rig.joint_vector_width(), 14);
        assert!(rig.cameras().iter().all(|c| c.geometry.is_some()));
        assert_eq!(rig.camera_names(), Rig::aloha_sim().camera_names());
    }

    fn sim_with(from: &str, to: &str) -> String {
        let text = BUILT_IN[0].1;
        assert!(text.contains(from), "{from}");
        text.replacen(from, to, 1)
    }

    #[test]
    fn bad_rigs_are_refused_with_what_is_wrong() {
        let cases = [
            (
                "control_rate_hz = 50.0",
                "control_rate_hz = 0.0",
                "control_rate_hz",
            ),
            ("joint_deg = 5.0", "joint_deg = -5.0", "joint_deg"),
            ("lift = 400", "lift = 0", "lift"),
            ("carried_by = \"left\"", "carried_by = \"third\"", "third"),
            ("name = \"cam_low\"", "name = \"cam_high\"", "cam_high"),
            (
                "yaw_rad = 3.1416 }",
                "yaw_rad = 3.1416, yaw_deg = 180.0 }",
                "yaw",
            ),
            ("name = \"right\"", "name = \"left\"", "left"),
            ("open_m = 0.058", "open_m = 0.01844", "finger"),
        ];
        for (from, to, named) in cases {
            let error =
                Rig::from_toml_str(&sim_with(from, to), RigSource::BuiltIn("x")).unwrap_err();
            assert!(matches!(error, RigError::Invalid { .. }), "{to}: {error:?}");
            assert!(error.to_string().contains(named), "{to}: {error}");
        }
        let error = Rig::from_toml_str(
            &sim_with(
                "control_rate_hz = 50.0",
                "control_rate_hz = 50.0\nspeed = 1",
            ),
            RigSource::BuiltIn("x"),
        )
        .unwrap_err();
        assert!(
            matches!(&error, RigError::Toml { message, .. } if message.contains("speed")),
            "{error:?}"
        );
        assert!(matches!(
            Rig::load("aloha-moon"),
            Err(RigError::UnknownRig { .. })
        ));
        assert!(matches!(
            Rig::load("/no/such/rig.toml"),
            Err(RigError::Io { .. })
        ));
    }
}
