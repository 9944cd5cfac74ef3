//! The arm description: which servo drives which joint, in which direction, within which
//! limits — read from a TOML file (a rig's `[arm]` table, `midmoe_rig`), with the ALOHA
//! follower (ViperX-300 6DOF) of the compiled-in rigs built in.
//!
//! Conventions:
//! - A joint angle in radians is `(pulses − 2048) · 2π/4096 + offset_radians`.
//! - `reverse` is the servo's Drive Mode bit 0. The servo applies it itself (it mirrors Goal
//!   and Present Position), so pulses on the bus are already in the joint's direction and the
//!   formula above does not change sign. Interbotix works the same way: its shoulder has
//!   Drive Mode 1 and position limits 841..=2867, which the plain formula turns into its URDF
//!   limits −106°..72°.
//! - A shadow servo (a second motor on the same joint) has Secondary ID = its primary's ID, so
//!   it executes every Write sent to the primary without replying. The host therefore writes
//!   only primaries ([`ArmDescription::write_ids`]); the shadow's own Drive Mode (the
//!   opposite of the primary's on the ALOHA arm, as it is mounted mirrored) makes it push the
//!   same way. EEPROM cannot be written through a Secondary ID, so setup writes each servo by
//!   its own ID ([`ArmDescription::servo_setups`]).
//! - Joint commands outside the limits are refused with an [`ArmError`], never clamped.
//!
//! This is configuration, not the control loop: it allocates freely. The per-cycle helpers
//! ([`Joint::goal_pulses`], [`Joint::pulses_to_radians`]) allocate only to build an error.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::control_table::{
    self, GOAL_POSITION, MAX_POSITION_LIMIT, OperatingMode, SECONDARY_ID_DISABLED, ServoModel,
    drive_mode,
};

/// Most joints an arm may have.
pub const MAX_JOINTS: usize = 16;
/// Most servos (primaries and shadows) an arm may have.
pub const MAX_SERVOS: usize = 32;
/// Highest servo ID (253 is reserved, 254 is broadcast).
pub const MAX_SERVO_ID: u8 = 252;

/// Maps the policy's gripper command (0 closed, 1 open) to a joint angle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperMapping {
    /// Joint angle at command 0 (closed), rad.
    pub closed_radians: f64,
    /// Joint angle at command 1 (open), rad.
    pub open_radians: f64,
}

impl GripperMapping {
    /// The angle for `normalized` in `0..=1`; `None` outside (or NaN).
    pub fn normalized_to_radians(&self, normalized: f64) -> Option<f64> {
        if !(0.0..=1.0).contains(&normalized) {
            return None;
        }
        // This form hits both ends exactly; the bound only removes rounding error so that a
        // command never lands an ulp beyond either end (the input was checked above).
        // `max`/`min` rather than `clamp`, which panics on NaN ends.
        let radians = self.closed_radians * (1.0 - normalized) + self.open_radians * normalized;
        let (low, high) = self.span();
        Some(radians.max(low).min(high))
    }

    /// The command for an angle: 0 at closed, 1 at open, not clamped (an observation may lie
    /// outside).
    pub fn radians_to_normalized(&self, radians: f64) -> f64 {
        (radians - self.closed_radians) / (self.open_radians - self.closed_radians)
    }

    fn span(&self) -> (f64, f64) {
        (
            self.closed_radians.min(self.open_radians),
            self.closed_radians.max(self.open_radians),
        )
    }
}

/// One joint and the servo that drives it (its primary).
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// Unique within the arm, e.g. "waist"; names the joint in commands and errors.
    pub name: String,
    /// Bus ID of the joint's primary servo.
    pub id: u8,
    /// The primary servo's model.
    pub model: ServoModel,
    /// Drive Mode bit 0 on the servo (see the module notes: no sign change on the host).
    pub reverse: bool,
    /// The mode the servo runs in (position for arm joints, current-based position for
    /// grippers).
    pub operating_mode: OperatingMode,
    /// Joint limits the host enforces on every command.
    pub min_radians: f64,
    /// Upper joint limit, rad (see `min_radians`).
    pub max_radians: f64,
    /// Added to the servo's angle to give the joint angle (calibration).
    pub offset_radians: f64,
    /// The servo's Min/Max Position Limit (52/48) in pulses; the servo enforces them in
    /// Position mode only.
    pub min_position_limit: i32,
    /// Upper position limit, pulses (see `min_position_limit`).
    pub max_position_limit: i32,
    /// Present on the gripper joint.
    pub gripper: Option<GripperMapping>,
}

impl Joint {
    /// The Drive Mode (10) value this joint's servo needs.
    pub fn drive_mode(&self) -> u8 {
        drive_mode_for(self.reverse)
    }

    /// The joint angle of a Present Position.
    pub fn pulses_to_radians(&self, pulses: i32) -> f64 {
        control_table::pulses_to_radians(pulses) + self.offset_radians
    }

    /// The Goal Position for a joint angle; refuses angles outside the joint limits.
    pub fn goal_pulses(&self, radians: f64) -> Result<i32, ArmError> {
        // NaN is outside every range, so it is refused here as well.
        if !(self.min_radians..=self.max_radians).contains(&radians) {
            return Err(self.out_of_limits(radians));
        }
        let pulses = control_table::radians_to_pulses(radians - self.offset_radians)
            .map_err(|_| self.out_of_limits(radians))?;
        // Holds for a validated joint (its limits map inside the reach); kept so a joint built
        // by hand cannot send the servo something it would refuse.
        if !self.pulse_reach().contains(&pulses) {
            return Err(self.out_of_limits(radians));
        }
        Ok(pulses)
    }

    /// The Goal Position span the joint limits allow, in pulses.
    pub fn goal_pulse_range(&self) -> Result<(i32, i32), ArmError> {
        let a = self.goal_pulses(self.min_radians)?;
        let b = self.goal_pulses(self.max_radians)?;
        Ok((a.min(b), a.max(b)))
    }

    /// The Goal Position for a gripper command in `0..=1` (0 closed, 1 open).
    pub fn gripper_goal_pulses(&self, normalized: f64) -> Result<i32, ArmError> {
        let mapping = self.gripper_mapping()?;
        let radians = mapping.normalized_to_radians(normalized).ok_or_else(|| {
            ArmError::GripperCommandOutOfRange {
                joint: self.name.clone(),
                value: normalized,
            }
        })?;
        self.goal_pulses(radians)
    }

    /// The gripper command (0 closed, 1 open) of a Present Position, not clamped.
    pub fn pulses_to_gripper_normalized(&self, pulses: i32) -> Result<f64, ArmError> {
        Ok(self
            .gripper_mapping()?
            .radians_to_normalized(self.pulses_to_radians(pulses)))
    }

    fn gripper_mapping(&self) -> Result<&GripperMapping, ArmError> {
        self.gripper.as_ref().ok_or_else(|| ArmError::NotAGripper {
            joint: self.name.clone(),
        })
    }

    /// Goal Positions the servo accepts: its position limits in Position mode, the extended
    /// range otherwise (the other position modes ignore the limits).
    fn pulse_reach(&self) -> std::ops::RangeInclusive<i32> {
        if self.operating_mode == OperatingMode::Position {
            self.min_position_limit..=self.max_position_limit
        } else {
            GOAL_POSITION.min..=GOAL_POSITION.max
        }
    }

    fn out_of_limits(&self, radians: f64) -> ArmError {
        ArmError::OutOfLimits {
            joint: self.name.clone(),
            radians,
            min: self.min_radians,
            max: self.max_radians,
        }
    }
}

/// A second servo on a joint, following its primary through the Secondary ID.
#[derive(Debug, Clone, PartialEq)]
pub struct Shadow {
    /// The joint whose primary it follows.
    pub joint: String,
    /// Its own bus ID.
    pub id: u8,
    /// Its model (the same as its primary's).
    pub model: ServoModel,
    /// Its own Drive Mode bit 0 (opposite to the primary's when mounted mirrored).
    pub reverse: bool,
}

/// Whether a servo drives a joint or shadows one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServoRole {
    /// Drives a joint; answers reads and takes the goals.
    Primary,
    /// Follows a primary through its Secondary ID; never addressed in the cycle.
    Shadow,
}

/// The EEPROM values one servo must hold for this arm (write each by its own ID, torque off).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServoSetup {
    /// Bus ID.
    pub id: u8,
    /// Model.
    pub model: ServoModel,
    /// Primary or shadow.
    pub role: ServoRole,
    /// Index into [`ArmDescription::joints`].
    pub joint: usize,
    /// Drive Mode (10): the reverse bit (see [`drive_mode`]).
    pub drive_mode: u8,
    /// The primary's ID for a shadow, [`SECONDARY_ID_DISABLED`] for a primary.
    pub secondary_id: u8,
    /// Operating Mode (11).
    pub operating_mode: OperatingMode,
    /// Min Position Limit (52), pulses.
    pub min_position_limit: i32,
    /// Max Position Limit (48), pulses.
    pub max_position_limit: i32,
}

/// A validated arm: joints in command order, plus shadows.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmDescription {
    name: String,
    baud_rate: u32,
    joints: Vec<Joint>,
    shadows: Vec<Shadow>,
}

impl ArmDescription {
    /// Validates and builds an arm (the checks [`ArmDescription::from_toml_str`] applies).
    pub fn new(
        name: impl Into<String>,
        baud_rate: u32,
        joints: Vec<Joint>,
        shadows: Vec<Shadow>,
    ) -> Result<Self, ArmError> {
        let arm = ArmDescription {
            name: name.into(),
            baud_rate,
            joints,
            shadows,
        };
        arm.validate()?;
        Ok(arm)
    }

    /// The ALOHA follower arm (a ViperX-300 6DOF): the `[arm]` of the compiled-in rig
    /// `aloha-bench` (`rig/aloha-bench.toml`, where every number's source is given;
    /// `aloha-sim` holds the same arm, a test checks).
    pub fn aloha_follower() -> Self {
        Self::from_rig(midmoe_rig::Rig::aloha_bench())
            .expect("the compiled-in rig's arm is valid (tested)")
    }

    /// The arm a rig describes: its `[arm]` table (the format of
    /// [`ArmDescription::from_toml_str`]).
    pub fn from_rig(rig: &midmoe_rig::Rig) -> Result<Self, ArmError> {
        #[derive(Deserialize)]
        struct RigArm {
            arm: ArmFile,
        }
        let text = rig.text();
        let file: RigArm = toml::from_str(text).map_err(|error| toml_error(text, &error))?;
        file.arm.into_description()
    }

    /// Parses and validates a TOML arm description (the format of a rig's `[arm]` table, e.g.
    /// `rig/aloha-bench.toml`, as a file of its own).
    pub fn from_toml_str(text: &str) -> Result<Self, ArmError> {
        let file: ArmFile = toml::from_str(text).map_err(|error| toml_error(text, &error))?;
        file.into_description()
    }

    /// Reads, parses and validates a TOML arm description.
    pub fn from_path(path: impl AsRef<Path>) -> Result<Self, ArmError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ArmError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_str(&text)
    }

    /// The description as TOML that [`ArmDescription::from_toml_str`] reads back equal.
    pub fn to_toml_string(&self) -> Result<String, ArmError> {
        Ok(toml::to_string_pretty(&ArmFile::from_description(self))?)
    }

    /// The arm's name, from the description.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Bus bit rate in bits per second.
    pub fn baud_rate(&self) -> u32 {
        self.baud_rate
    }

    /// Joints in command order (the order of the policy's joint vector).
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// Second servos on joints, each following its joint's primary.
    pub fn shadows(&self) -> &[Shadow] {
        &self.shadows
    }

    /// The index of the joint named `name` in [`joints`](Self::joints), if any.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// The joint named `name`; [`ArmError::UnknownJoint`] if there is none.
    pub fn joint(&self, name: &str) -> Result<&Joint, ArmError> {
        self.joints
            .iter()
            .find(|j| j.name == name)
            .ok_or_else(|| ArmError::UnknownJoint {
                name: name.to_owned(),
            })
    }

    /// The Goal Position for `radians` on the named joint, refused outside its limits.
    pub fn joint_to_goal_pulses(&self, joint: &str, radians: f64) -> Result<i32, ArmError> {
        self.joint(joint)?.goal_pulses(radians)
    }

    /// `(ID, Goal Position)` for a whole joint vector, in joint order, ready for a Sync Write.
    /// Every joint — the gripper too — takes radians here.
    pub fn goal_positions(&self, radians: &[f64]) -> Result<Vec<(u8, i32)>, ArmError> {
        if radians.len() != self.joints.len() {
            return Err(ArmError::WrongJointCount {
                expected: self.joints.len(),
                actual: radians.len(),
            });
        }
        self.joints
            .iter()
            .zip(radians)
            .map(|(joint, &r)| Ok((joint.id, joint.goal_pulses(r)?)))
            .collect()
    }

    /// IDs a joint write goes to: the primaries, in joint order. Shadows are not written; they
    /// follow their primary through the Secondary ID.
    pub fn write_ids(&self) -> Vec<u8> {
        self.joints.iter().map(|j| j.id).collect()
    }

    /// IDs to read joint state from (Sync Read): the primaries, in joint order, so reply `i`
    /// is joint `i`.
    pub fn read_ids(&self) -> Vec<u8> {
        self.write_ids()
    }

    /// Every servo on the bus, shadows included, ascending (ping, health, hardware errors).
    pub fn all_ids(&self) -> Vec<u8> {
        let mut ids: Vec<u8> = self
            .joints
            .iter()
            .map(|j| j.id)
            .chain(self.shadows.iter().map(|s| s.id))
            .collect();
        ids.sort_unstable();
        ids
    }

    /// The shadows of a joint.
    pub fn shadows_of<'a>(&'a self, joint: &'a str) -> impl Iterator<Item = &'a Shadow> + 'a {
        self.shadows.iter().filter(move |s| s.joint == joint)
    }

    /// The EEPROM setup of every servo, primaries (joint order) then shadows. A shadow takes
    /// its primary's operating mode and position limits, as Interbotix configures them.
    pub fn servo_setups(&self) -> Vec<ServoSetup> {
        let primaries = self.joints.iter().enumerate().map(|(index, j)| ServoSetup {
            id: j.id,
            model: j.model,
            role: ServoRole::Primary,
            joint: index,
            drive_mode: j.drive_mode(),
            secondary_id: SECONDARY_ID_DISABLED,
            operating_mode: j.operating_mode,
            min_position_limit: j.min_position_limit,
            max_position_limit: j.max_position_limit,
        });
        let shadows = self.shadows.iter().filter_map(|s| {
            let index = self.joint_index(&s.joint)?;
            let primary = self.joints.get(index)?;
            Some(ServoSetup {
                id: s.id,
                model: s.model,
                role: ServoRole::Shadow,
                joint: index,
                drive_mode: drive_mode_for(s.reverse),
                secondary_id: primary.id,
                operating_mode: primary.operating_mode,
                min_position_limit: primary.min_position_limit,
                max_position_limit: primary.max_position_limit,
            })
        });
        primaries.chain(shadows).collect()
    }

    fn validate(&self) -> Result<(), ArmError> {
        if self.joints.is_empty() || self.joints.len() > MAX_JOINTS {
            return Err(ArmError::JointCount {
                count: self.joints.len(),
            });
        }
        let servo_count = self.joints.len() + self.shadows.len();
        if servo_count > MAX_SERVOS {
            return Err(ArmError::ServoCount { count: servo_count });
        }
        if control_table::baud_rate_code(self.baud_rate).is_none() {
            return Err(ArmError::UnsupportedBaudRate {
                baud_rate: self.baud_rate,
            });
        }
        let mut ids = IdRegistry::default();
        let mut names = HashMap::new();
        for joint in &self.joints {
            if joint.name.is_empty() {
                return Err(ArmError::EmptyJointName);
            }
            if names.insert(joint.name.as_str(), joint.model).is_some() {
                return Err(ArmError::DuplicateJointName {
                    name: joint.name.clone(),
                });
            }
            ids.claim(joint.id, || joint_label(&joint.name))?;
            validate_joint(joint)?;
        }
        for shadow in &self.shadows {
            let Some(&joint_model) = names.get(shadow.joint.as_str()) else {
                return Err(ArmError::ShadowOfUnknownJoint {
                    id: shadow.id,
                    joint: shadow.joint.clone(),
                });
            };
            if shadow.model != joint_model {
                return Err(ArmError::ShadowModelMismatch {
                    id: shadow.id,
                    joint: shadow.joint.clone(),
                    shadow_model: shadow.model,
                    joint_model,
                });
            }
            ids.claim(shadow.id, || shadow_label(&shadow.joint))?;
        }
        Ok(())
    }
}

fn drive_mode_for(reverse: bool) -> u8 {
    if reverse { drive_mode::REVERSE } else { 0 }
}

fn joint_label(name: &str) -> String {
    format!("joint {name:?}")
}

fn shadow_label(joint: &str) -> String {
    format!("shadow of {joint:?}")
}

/// Who holds which ID, to report both owners of a duplicate.
#[derive(Default)]
struct IdRegistry {
    owners: HashMap<u8, String>,
}

impl IdRegistry {
    fn claim(&mut self, id: u8, label: impl FnOnce() -> String) -> Result<(), ArmError> {
        let label = label();
        if id > MAX_SERVO_ID {
            return Err(ArmError::InvalidId {
                servo: label,
                id: i64::from(id),
            });
        }
        if let Some(first) = self.owners.get(&id) {
            return Err(ArmError::DuplicateId {
                id,
                first: first.clone(),
                second: label,
            });
        }
        self.owners.insert(id, label);
        Ok(())
    }
}

fn validate_joint(joint: &Joint) -> Result<(), ArmError> {
    let name = || joint.name.clone();
    if !(joint.min_radians.is_finite()
        && joint.max_radians.is_finite()
        && joint.min_radians < joint.max_radians)
    {
        return Err(ArmError::InvalidLimits {
            joint: name(),
            min: joint.min_radians,
            max: joint.max_radians,
        });
    }
    if !joint.offset_radians.is_finite() {
        return Err(ArmError::InvalidOffset {
            joint: name(),
            offset: joint.offset_radians,
        });
    }
    let (min_pulses, max_pulses) = (joint.min_position_limit, joint.max_position_limit);
    if !(0 <= min_pulses && min_pulses < max_pulses && max_pulses <= MAX_POSITION_LIMIT.max) {
        return Err(ArmError::InvalidPositionLimits {
            joint: name(),
            min: i64::from(min_pulses),
            max: i64::from(max_pulses),
        });
    }
    // Every angle between the limits maps between their pulses (rounding is monotonic), so
    // checking both ends proves every accepted command reaches the servo.
    let reach = joint.pulse_reach();
    for radians in [joint.min_radians, joint.max_radians] {
        let reachable = control_table::radians_to_pulses(radians - joint.offset_radians)
            .is_ok_and(|pulses| reach.contains(&pulses));
        if !reachable {
            return Err(ArmError::LimitBeyondServo {
                joint: name(),
                radians,
                min: *reach.start(),
                max: *reach.end(),
            });
        }
    }
    if let Some(gripper) = &joint.gripper {
        let limits = joint.min_radians..=joint.max_radians;
        let valid = limits.contains(&gripper.closed_radians)
            && limits.contains(&gripper.open_radians)
            && gripper.closed_radians != gripper.open_radians;
        if !valid {
            return Err(ArmError::InvalidGripper {
                joint: name(),
                closed: gripper.closed_radians,
                open: gripper.open_radians,
            });
        }
    }
    Ok(())
}

/// Why an arm description is invalid or a joint command was refused.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    /// The description file cannot be read.
    #[error("cannot read arm description {path}", path = path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The TOML does not parse or does not have the expected shape. `message` is the toml
    /// crate's, which names the line and column; they are also given as numbers (1-based).
    #[error("malformed arm description: {message}")]
    Toml {
        /// 1-based line of the error, when the toml crate gives a position.
        line: Option<usize>,
        /// 1-based column of the error.
        column: Option<usize>,
        /// The toml crate's message.
        message: String,
    },
    /// The description cannot be written as TOML.
    #[error("cannot write the arm description as TOML")]
    Serialize(#[from] toml::ser::Error),
    /// A servo names a model this crate does not know.
    #[error("{servo}: unknown servo model {model:?} (known: XM430-W350, XM540-W270)")]
    UnknownModel {
        /// Which servo, e.g. `joint "elbow"` or `shadow of "elbow"`.
        servo: String,
        /// The model name given.
        model: String,
    },
    /// A joint names an operating mode that is not one of [`OperatingMode::name`]'s.
    #[error(
        "joint {joint:?}: unknown operating mode {mode:?} (known: current, velocity, position, \
         extended_position, current_based_position, pwm)"
    )]
    UnknownOperatingMode {
        /// The joint's name.
        joint: String,
        /// The mode name given.
        mode: String,
    },
    /// A servo ID outside `0..=`[`MAX_SERVO_ID`].
    #[error("{servo}: ID {id} is outside 0..=252")]
    InvalidId {
        /// Which servo, e.g. `joint "elbow"` or `shadow of "elbow"`.
        servo: String,
        /// The ID given.
        id: i64,
    },
    /// Two servos share an ID.
    #[error("ID {id} is used by both {first} and {second}")]
    DuplicateId {
        /// The ID.
        id: u8,
        /// The servo that claimed it first (e.g. `joint "elbow"`).
        first: String,
        /// The second servo using it.
        second: String,
    },
    /// Two joints share a name.
    #[error("joint name {name:?} is used more than once")]
    DuplicateJointName {
        /// The name.
        name: String,
    },
    /// A joint's name is empty.
    #[error("a joint has an empty name")]
    EmptyJointName,
    /// A shadow names a joint the arm does not have.
    #[error("shadow ID {id} follows unknown joint {joint:?}")]
    ShadowOfUnknownJoint {
        /// The shadow's ID.
        id: u8,
        /// The joint name given.
        joint: String,
    },
    /// A shadow is another model than the primary it follows.
    #[error(
        "shadow ID {id} is an {shadow_model} but joint {joint:?} is driven by an {joint_model}"
    )]
    ShadowModelMismatch {
        /// The shadow's ID.
        id: u8,
        /// The joint's name.
        joint: String,
        /// The shadow's model.
        shadow_model: ServoModel,
        /// The primary's model.
        joint_model: ServoModel,
    },
    /// Joint limits that are not finite or not `min < max`.
    #[error("joint {joint:?}: limits {min}..={max} rad must be finite with min < max")]
    InvalidLimits {
        /// The joint's name.
        joint: String,
        /// Lower limit given, rad.
        min: f64,
        /// Upper limit given, rad.
        max: f64,
    },
    /// Servo position limits outside `0 <= min < max <= 4095`.
    #[error(
        "joint {joint:?}: position limits {min}..={max} pulses must satisfy 0 <= min < max <= 4095"
    )]
    InvalidPositionLimits {
        /// The joint's name.
        joint: String,
        /// Min Position Limit given, pulses.
        min: i64,
        /// Max Position Limit given, pulses.
        max: i64,
    },
    /// A joint limit maps to a Goal Position the servo would refuse.
    #[error(
        "joint {joint:?}: limit {radians} rad is beyond what the servo accepts ({min}..={max} pulses)"
    )]
    LimitBeyondServo {
        /// The joint's name.
        joint: String,
        /// The limit, rad.
        radians: f64,
        /// Lowest Goal Position the servo accepts, pulses.
        min: i32,
        /// Highest Goal Position the servo accepts, pulses.
        max: i32,
    },
    /// A calibration offset that is not finite.
    #[error("joint {joint:?}: offset {offset} rad is not finite")]
    InvalidOffset {
        /// The joint's name.
        joint: String,
        /// The offset given, rad.
        offset: f64,
    },
    /// Gripper angles that are equal or outside the joint limits.
    #[error(
        "joint {joint:?}: gripper closed {closed} / open {open} rad must differ and lie within the joint limits"
    )]
    InvalidGripper {
        /// The joint's name.
        joint: String,
        /// Closed angle given, rad.
        closed: f64,
        /// Open angle given, rad.
        open: f64,
    },
    /// A bus bit rate the X-series has no Baud Rate code for.
    #[error(
        "unsupported baud rate {baud_rate} bps (X-series: 9600, 57600, 115200, 1M, 2M, 3M, 4M, 4.5M)"
    )]
    UnsupportedBaudRate {
        /// The rate given, bits per second.
        baud_rate: u32,
    },
    /// No joints, or more than [`MAX_JOINTS`].
    #[error("an arm has 1..={MAX_JOINTS} joints, this one has {count}")]
    JointCount {
        /// Joints given.
        count: usize,
    },
    /// More than [`MAX_SERVOS`] servos (primaries and shadows).
    #[error("an arm has at most {MAX_SERVOS} servos, this one has {count}")]
    ServoCount {
        /// Servos given.
        count: usize,
    },
    /// No joint has this name.
    #[error("unknown joint {name:?}")]
    UnknownJoint {
        /// The name asked for.
        name: String,
    },
    /// A joint vector of the wrong length.
    #[error("expected {expected} joint values, got {actual}")]
    WrongJointCount {
        /// Joints the arm has.
        expected: usize,
        /// Values given.
        actual: usize,
    },
    /// A commanded angle outside the joint limits (or NaN): refused, never clamped.
    #[error("joint {joint:?}: {radians} rad is outside its limits {min}..={max} rad")]
    OutOfLimits {
        /// The joint's name.
        joint: String,
        /// The angle commanded, rad.
        radians: f64,
        /// Lower joint limit, rad.
        min: f64,
        /// Upper joint limit, rad.
        max: f64,
    },
    /// A gripper command for a joint without a [`GripperMapping`].
    #[error("joint {joint:?} is not a gripper")]
    NotAGripper {
        /// The joint's name.
        joint: String,
    },
    /// A gripper command outside `0..=1` (or NaN).
    #[error("joint {joint:?}: gripper command {value} is outside 0..=1")]
    GripperCommandOutOfRange {
        /// The joint's name.
        joint: String,
        /// The command given.
        value: f64,
    },
}

fn toml_error(text: &str, error: &toml::de::Error) -> ArmError {
    let (line, column) = match error.span() {
        Some(span) => line_and_column(text, span),
        None => (None, None),
    };
    ArmError::Toml {
        line,
        column,
        message: error.to_string(),
    }
}

/// 1-based line and column (in characters) of a byte span's start.
fn line_and_column(text: &str, span: Range<usize>) -> (Option<usize>, Option<usize>) {
    let Some(before) = text.get(..span.start) else {
        return (None, None);
    };
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (Some(line), Some(column))
}

// ---------------------------------------------------------------------------------------------
// The file format. Kept apart from the validated types so that every field can be checked
// with an error that names the joint (a model string, an ID that is not a u8).
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ArmFile {
    name: String,
    baud_rate: u32,
    #[serde(default, rename = "joint")]
    joints: Vec<JointFile>,
    #[serde(default, rename = "shadow", skip_serializing_if = "Vec::is_empty")]
    shadows: Vec<ShadowFile>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointFile {
    name: String,
    id: i64,
    model: String,
    #[serde(default)]
    reverse: bool,
    #[serde(default = "default_operating_mode")]
    operating_mode: String,
    min_radians: f64,
    max_radians: f64,
    #[serde(default)]
    offset_radians: f64,
    #[serde(default = "default_min_position_limit")]
    min_position_limit: i64,
    #[serde(default = "default_max_position_limit")]
    max_position_limit: i64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    gripper: Option<GripperFile>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GripperFile {
    closed_radians: f64,
    open_radians: f64,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ShadowFile {
    joint: String,
    id: i64,
    model: String,
    #[serde(default)]
    reverse: bool,
}

fn default_operating_mode() -> String {
    OperatingMode::Position.name().to_owned()
}

fn default_min_position_limit() -> i64 {
    0
}

fn default_max_position_limit() -> i64 {
    i64::from(MAX_POSITION_LIMIT.max)
}

fn parse_model(servo: impl FnOnce() -> String, model: &str) -> Result<ServoModel, ArmError> {
    ServoModel::parse(model).map_err(|_| ArmError::UnknownModel {
        servo: servo(),
        model: model.to_owned(),
    })
}

fn parse_id(servo: impl FnOnce() -> String, id: i64) -> Result<u8, ArmError> {
    u8::try_from(id)
        .ok()
        .filter(|&id| id <= MAX_SERVO_ID)
        .ok_or_else(|| ArmError::InvalidId { servo: servo(), id })
}

impl ArmFile {
    fn into_description(self) -> Result<ArmDescription, ArmError> {
        let joints = self
            .joints
            .into_iter()
            .map(JointFile::into_joint)
            .collect::<Result<Vec<_>, _>>()?;
        let shadows = self
            .shadows
            .into_iter()
            .map(ShadowFile::into_shadow)
            .collect::<Result<Vec<_>, _>>()?;
        ArmDescription::new(self.name, self.baud_rate, joints, shadows)
    }

    fn from_description(arm: &ArmDescription) -> Self {
        ArmFile {
            name: arm.name.clone(),
            baud_rate: arm.baud_rate,
            joints: arm.joints.iter().map(JointFile::from_joint).collect(),
            shadows: arm.shadows.iter().map(ShadowFile::from_shadow).collect(),
        }
    }
}

impl JointFile {
    fn into_joint(self) -> Result<Joint, ArmError> {
        let label = || joint_label(&self.name);
        let model = parse_model(label, &self.model)?;
        let id = parse_id(label, self.id)?;
        let operating_mode = OperatingMode::parse(&self.operating_mode).ok_or_else(|| {
            ArmError::UnknownOperatingMode {
                joint: self.name.clone(),
                mode: self.operating_mode.clone(),
            }
        })?;
        let limits = (
            i32::try_from(self.min_position_limit),
            i32::try_from(self.max_position_limit),
        );
        let (Ok(min_position_limit), Ok(max_position_limit)) = limits else {
            return Err(ArmError::InvalidPositionLimits {
                joint: self.name,
                min: self.min_position_limit,
                max: self.max_position_limit,
            });
        };
        Ok(Joint {
            model,
            id,
            operating_mode,
            reverse: self.reverse,
            min_radians: self.min_radians,
            max_radians: self.max_radians,
            offset_radians: self.offset_radians,
            min_position_limit,
            max_position_limit,
            gripper: self.gripper.map(|g| GripperMapping {
                closed_radians: g.closed_radians,
                open_radians: g.open_radians,
            }),
            name: self.name,
        })
    }

    fn from_joint(joint: &Joint) -> Self {
        JointFile {
            name: joint.name.clone(),
            id: i64::from(joint.id),
            model: joint.model.name().to_owned(),
            reverse: joint.reverse,
            operating_mode: joint.operating_mode.name().to_owned(),
            min_radians: joint.min_radians,
            max_radians: joint.max_radians,
            offset_radians: joint.offset_radians,
            min_position_limit: i64::from(joint.min_position_limit),
            max_position_limit: i64::from(joint.max_position_limit),
            gripper: joint.gripper.map(|g| GripperFile {
                closed_radians: g.closed_radians,
                open_radians: g.open_radians,
            }),
        }
    }
}

impl ShadowFile {
    fn into_shadow(self) -> Result<Shadow, ArmError> {
        let label = || shadow_label(&self.joint);
        Ok(Shadow {
            model: parse_model(label, &self.model)?,
            id: parse_id(label, self.id)?,
            reverse: self.reverse,
            joint: self.joint,
        })
    }

    fn from_shadow(shadow: &Shadow) -> Self {
        ShadowFile {
            joint: shadow.joint.clone(),
            id: i64::from(shadow.id),
            model: shadow.model.name().to_owned(),
            reverse: shadow.reverse,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn aloha_toml() -> String {
        ArmDescription::aloha_follower()
            .to_toml_string()
            .expect("serialises")
    }

    /// The built-in ALOHA TOML with one line replaced.
    fn aloha_with(from: &str, to: &str) -> String {
        let text = aloha_toml();
        assert!(text.contains(from), "{from:?} not in\n{text}");
        text.replacen(from, to, 1)
    }

    #[test]
    fn builtin_default_is_valid_and_matches_the_aloha_layout() {
        let arm = ArmDescription::aloha_follower();
        arm.validate().expect("the built-in default validates");
        assert_eq!(arm.baud_rate(), 1_000_000);
        let names: Vec<_> = arm.joints().iter().map(|j| j.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "waist",
                "shoulder",
                "elbow",
                "forearm_roll",
                "wrist_angle",
                "wrist_rotate",
                "gripper"
            ]
        );
        assert_eq!(arm.all_ids(), (1..=9).collect::<Vec<u8>>());
        assert_eq!(arm.write_ids(), [1, 2, 4, 6, 7, 8, 9]);
        assert_eq!(arm.read_ids(), arm.write_ids());
        for setup in arm.servo_setups() {
            let expected = if setup.id <= 7 {
                ServoModel::Xm540W270
            } else {
                ServoModel::Xm430W350
            };
            assert_eq!(setup.model, expected, "ID {}", setup.id);
        }
        let reversed: Vec<_> = arm
            .joints()
            .iter()
            .filter(|j| j.reverse)
            .map(|j| j.name.as_str())
            .collect();
        assert_eq!(reversed, ["shoulder", "elbow", "wrist_angle"]);
        assert_eq!(
            arm.joint("gripper").unwrap().operating_mode,
            OperatingMode::CurrentBasedPosition
        );
    }

    #[test]
    fn shadows_mirror_their_primary_through_the_secondary_id() {
        let arm = ArmDescription::aloha_follower();
        let setups = arm.servo_setups();
        let by_id = |id| {
            setups
                .iter()
                .find(|s| s.id == id)
                .copied()
                .expect("servo exists")
        };
        // As in Interbotix aloha_vx300s.yaml: primaries Drive Mode 1, shadows 0.
        for (primary, shadow) in [(2, 3), (4, 5)] {
            let (p, s) = (by_id(primary), by_id(shadow));
            assert_eq!(
                (p.role, p.drive_mode, p.secondary_id),
                (ServoRole::Primary, 1, 255)
            );
            assert_eq!(
                (s.role, s.drive_mode, s.secondary_id),
                (ServoRole::Shadow, 0, primary)
            );
            assert_eq!(
                (s.min_position_limit, s.max_position_limit),
                (p.min_position_limit, p.max_position_limit)
            );
            assert_eq!(s.joint, p.joint);
        }
        assert_eq!(by_id(1).secondary_id, SECONDARY_ID_DISABLED);
        assert_eq!(
            arm.shadows_of("shoulder").map(|s| s.id).collect::<Vec<_>>(),
            [3]
        );
        assert_eq!(arm.shadows_of("waist").count(), 0);
    }

    #[test]
    fn limits_follow_the_interbotix_urdf_and_servo_limits() {
        let arm = ArmDescription::aloha_follower();
        let degrees = |joint: &str| {
            let j = arm.joint(joint).unwrap();
            (j.min_radians.to_degrees(), j.max_radians.to_degrees())
        };
        let close =
            |(a, b): (f64, f64), (c, d): (f64, f64)| (a - c).abs() < 0.1 && (b - d).abs() < 0.1;
        assert!(
            close(degrees("shoulder"), (-106.0, 72.0)),
            "{:?}",
            degrees("shoulder")
        );
        assert!(
            close(degrees("elbow"), (-101.0, 91.93)),
            "{:?}",
            degrees("elbow")
        );
        assert!(
            close(degrees("wrist_angle"), (-107.0, 128.0)),
            "{:?}",
            degrees("wrist_angle")
        );
        for joint in ["waist", "forearm_roll", "wrist_rotate"] {
            assert!(
                close(degrees(joint), (-180.0, 179.91)),
                "{joint}: {:?}",
                degrees(joint)
            );
        }
        // Each limit reaches the servo exactly at, or just inside, its position limit.
        let shoulder = arm.joint("shoulder").unwrap();
        assert_eq!(shoulder.goal_pulse_range().unwrap(), (842, 2867));
        assert_eq!(
            arm.joint("elbow").unwrap().goal_pulse_range().unwrap(),
            (899, 3094)
        );
        assert_eq!(
            arm.joint("waist").unwrap().goal_pulse_range().unwrap(),
            (0, 4095)
        );
    }

    #[test]
    fn goal_pulses_convert_and_refuse_out_of_limit_commands() {
        let arm = ArmDescription::aloha_follower();
        assert_eq!(arm.joint_to_goal_pulses("waist", 0.0).unwrap(), 2048);
        assert_eq!(
            arm.joint_to_goal_pulses("waist", std::f64::consts::FRAC_PI_2)
                .unwrap(),
            3072
        );
        // Reverse joints use the same formula: the servo mirrors itself.
        assert_eq!(
            arm.joint_to_goal_pulses("shoulder", -std::f64::consts::FRAC_PI_2)
                .unwrap(),
            1024
        );
        let error = arm.joint_to_goal_pulses("shoulder", 1.3).unwrap_err();
        assert!(
            matches!(&error, ArmError::OutOfLimits { joint, radians, .. } if joint == "shoulder" && *radians == 1.3),
            "{error}"
        );
        assert!(format!("{error}").contains("shoulder"));
        assert!(matches!(
            arm.joint_to_goal_pulses("elbow", f64::NAN),
            Err(ArmError::OutOfLimits { .. })
        ));
        assert!(matches!(
            arm.joint_to_goal_pulses("elbow", f64::INFINITY),
            Err(ArmError::OutOfLimits { .. })
        ));
        assert!(matches!(
            arm.joint_to_goal_pulses("knee", 0.0),
            Err(ArmError::UnknownJoint { .. })
        ));

        let pose = [0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 1.0];
        let targets = arm.goal_positions(&pose).unwrap();
        assert_eq!(
            targets.iter().map(|t| t.0).collect::<Vec<_>>(),
            arm.write_ids()
        );
        for ((_, pulses), (joint, radians)) in targets.iter().zip(arm.joints().iter().zip(pose)) {
            assert!(
                (joint.pulses_to_radians(*pulses) - radians).abs()
                    <= control_table::RADIANS_PER_PULSE / 2.0
            );
        }
        assert!(matches!(
            arm.goal_positions(&pose[..3]),
            Err(ArmError::WrongJointCount {
                expected: 7,
                actual: 3
            })
        ));
    }

    #[test]
    fn offset_shifts_both_directions() {
        let mut arm = ArmDescription::aloha_follower();
        let waist = arm.joints.first_mut().unwrap();
        waist.offset_radians = 0.1;
        waist.min_radians = -3.0;
        waist.max_radians = 3.0;
        arm.validate().unwrap();
        let waist = arm.joint("waist").unwrap();
        let pulses = waist.goal_pulses(0.1).unwrap();
        assert_eq!(pulses, 2048);
        assert!((waist.pulses_to_radians(2048) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn gripper_normalised_radian_pulse_mapping() {
        let arm = ArmDescription::aloha_follower();
        let gripper = arm.joint("gripper").unwrap();
        assert_eq!(gripper.gripper_goal_pulses(0.0).unwrap(), 2452);
        assert_eq!(gripper.gripper_goal_pulses(1.0).unwrap(), 3105);
        assert_eq!(gripper.goal_pulse_range().unwrap(), (2452, 3105));
        let half = gripper.gripper_goal_pulses(0.5).unwrap();
        assert!((gripper.pulses_to_gripper_normalized(half).unwrap() - 0.5).abs() < 0.002);
        for bad in [-0.01, 1.01, f64::NAN] {
            assert!(
                matches!(
                    gripper.gripper_goal_pulses(bad),
                    Err(ArmError::GripperCommandOutOfRange { .. })
                ),
                "{bad}"
            );
        }
        let mapping = gripper.gripper.unwrap();
        assert_eq!(mapping.normalized_to_radians(0.0), Some(0.6197));
        assert_eq!(mapping.normalized_to_radians(1.0), Some(1.6214));
        assert_eq!(mapping.radians_to_normalized(1.6214), 1.0);
        // Every command in 0..=1 reaches the servo.
        for step in 0..=1000 {
            assert!(
                gripper
                    .gripper_goal_pulses(f64::from(step) / 1000.0)
                    .is_ok(),
                "{step}"
            );
        }
        let waist = arm.joint("waist").unwrap();
        assert!(matches!(
            waist.gripper_goal_pulses(0.5),
            Err(ArmError::NotAGripper { .. })
        ));
    }

    #[test]
    fn toml_round_trip() {
        let arm = ArmDescription::aloha_follower();
        let text = arm.to_toml_string().unwrap();
        assert_eq!(ArmDescription::from_toml_str(&text).unwrap(), arm);
        // Another arm: two joints, an offset, no shadows, a non-default operating mode.
        let mut other = ArmDescription::aloha_follower();
        other.joints.truncate(2);
        other.shadows.retain(|s| s.joint == "shoulder");
        if let Some(j) = other.joints.first_mut() {
            j.offset_radians = -0.25;
            j.min_radians = -2.0;
            j.operating_mode = OperatingMode::ExtendedPosition;
        }
        other.validate().unwrap();
        let back = ArmDescription::from_toml_str(&other.to_toml_string().unwrap()).unwrap();
        assert_eq!(back, other);
    }

    #[test]
    fn every_built_in_rig_has_the_follower_arm() {
        for (name, _) in midmoe_rig::BUILT_IN {
            let rig = midmoe_rig::Rig::built_in(name).unwrap();
            assert_eq!(
                ArmDescription::from_rig(&rig).unwrap(),
                ArmDescription::aloha_follower(),
                "{name}"
            );
        }
        // An arm file of its own reads the same as the rig's table.
        let text = ArmDescription::aloha_follower().to_toml_string().unwrap();
        assert_eq!(
            ArmDescription::from_toml_str(&text).unwrap(),
            ArmDescription::aloha_follower()
        );
    }

    #[test]
    fn optional_fields_take_defaults() {
        let text = r#"
            name = "one_joint"
            baud_rate = 4000000
            [[joint]]
            name = "pan"
            id = 0
            model = "xm430-w350"
            min_radians = -1
            max_radians = 1
        "#;
        let arm = ArmDescription::from_toml_str(text).unwrap();
        let pan = arm.joint("pan").unwrap();
        assert_eq!(
            (pan.id, pan.reverse, pan.operating_mode),
            (0, false, OperatingMode::Position)
        );
        assert_eq!(
            (
                pan.min_position_limit,
                pan.max_position_limit,
                pan.offset_radians
            ),
            (0, 4095, 0.0)
        );
        assert!(arm.shadows().is_empty());
    }

    #[test]
    fn malformed_toml_reports_line_and_column() {
        let text = "name = \"x\"\nbaud_rate = 1000000\n[[joint]\nname = 1\n";
        let error = ArmDescription::from_toml_str(text).unwrap_err();
        let ArmError::Toml {
            line,
            column,
            message,
        } = &error
        else {
            panic!("{error:?}")
        };
        assert_eq!(*line, Some(3));
        assert!(column.is_some());
        assert!(message.contains("line 3"), "{message}");
        // Wrong types and unknown keys are shape errors with a position too.
        let error =
            ArmDescription::from_toml_str(&aloha_with("id = 1\n", "id = \"one\"\n")).unwrap_err();
        assert!(
            matches!(error, ArmError::Toml { line: Some(_), .. }),
            "{error}"
        );
        let error = ArmDescription::from_toml_str(&aloha_with("id = 1\n", "id = 1\nspeed = 3\n"))
            .unwrap_err();
        assert!(format!("{error}").contains("speed"), "{error}");
    }

    #[test]
    fn unknown_model_is_named() {
        let error = ArmDescription::from_toml_str(&aloha_with(
            "model = \"XM430-W350\"",
            "model = \"XL330-M288\"",
        ))
        .unwrap_err();
        assert!(
            matches!(&error, ArmError::UnknownModel { servo, model } if servo == "joint \"wrist_rotate\"" && model == "XL330-M288"),
            "{error:?}"
        );
        assert!(format!("{error}").contains("XL330-M288"));
    }

    #[test]
    fn duplicate_ids_are_refused() {
        let error = ArmDescription::from_toml_str(&aloha_with("id = 5\n", "id = 4\n")).unwrap_err();
        assert!(
            matches!(&error, ArmError::DuplicateId { id: 4, first, second } if first == "joint \"elbow\"" && second == "shadow of \"elbow\""),
            "{error:?}"
        );
        let error = ArmDescription::from_toml_str(&aloha_with("id = 2\n", "id = 1\n")).unwrap_err();
        assert!(
            matches!(error, ArmError::DuplicateId { id: 1, .. }),
            "{error:?}"
        );
    }

    #[test]
    fn shadow_of_unknown_joint_is_refused() {
        let text = aloha_with("joint = \"elbow\"", "joint = \"ankle\"");
        let error = ArmDescription::from_toml_str(&text).unwrap_err();
        assert!(
            matches!(&error, ArmError::ShadowOfUnknownJoint { id: 5, joint } if joint == "ankle"),
            "{error:?}"
        );
        // A shadow of another model cannot mirror its primary.
        let mut arm = ArmDescription::aloha_follower();
        if let Some(s) = arm.shadows.first_mut() {
            s.model = ServoModel::Xm430W350;
        }
        assert!(matches!(
            arm.validate(),
            Err(ArmError::ShadowModelMismatch { id: 3, .. })
        ));
    }

    #[test]
    fn bad_limits_are_refused() {
        let min_above_max = aloha_with("min_radians = -1.85004", "min_radians = 1.3");
        let error = ArmDescription::from_toml_str(&min_above_max).unwrap_err();
        assert!(
            matches!(&error, ArmError::InvalidLimits { joint, .. } if joint == "shoulder"),
            "{error:?}"
        );
        let equal = aloha_with("min_radians = -1.85004", "min_radians = 1.25663");
        assert!(matches!(
            ArmDescription::from_toml_str(&equal),
            Err(ArmError::InvalidLimits { .. })
        ));
        let nan = aloha_with("min_radians = -1.85004", "min_radians = nan");
        assert!(matches!(
            ArmDescription::from_toml_str(&nan),
            Err(ArmError::InvalidLimits { .. })
        ));
        let pulses = aloha_with("min_position_limit = 841", "min_position_limit = 2867");
        assert!(matches!(
            ArmDescription::from_toml_str(&pulses),
            Err(ArmError::InvalidPositionLimits { .. })
        ));
        let huge = aloha_with(
            "max_position_limit = 2867",
            "max_position_limit = 99999999999",
        );
        assert!(matches!(
            ArmDescription::from_toml_str(&huge),
            Err(ArmError::InvalidPositionLimits { .. })
        ));
        // The URDF's 92° is pulse 3095, one past the elbow's Max Position Limit.
        let beyond = aloha_with("max_radians = 1.60454", "max_radians = 1.6057029118347832");
        let error = ArmDescription::from_toml_str(&beyond).unwrap_err();
        assert!(
            matches!(error, ArmError::LimitBeyondServo { max: 3094, .. }),
            "{error:?}"
        );
        let gripper = aloha_with("open_radians = 1.6214", "open_radians = 1.7");
        assert!(matches!(
            ArmDescription::from_toml_str(&gripper),
            Err(ArmError::InvalidGripper { .. })
        ));
    }

    #[test]
    fn ids_outside_the_servo_range_are_refused() {
        for bad in ["253", "300", "-1"] {
            let error =
                ArmDescription::from_toml_str(&aloha_with("id = 9\n", &format!("id = {bad}\n")))
                    .unwrap_err();
            assert!(
                matches!(&error, ArmError::InvalidId { servo, id } if servo == "joint \"gripper\"" && id.to_string() == bad),
                "{bad}: {error:?}"
            );
        }
        let shadow =
            ArmDescription::from_toml_str(&aloha_with("id = 3\n", "id = 254\n")).unwrap_err();
        assert!(
            matches!(shadow, ArmError::InvalidId { id: 254, .. }),
            "{shadow:?}"
        );
    }

    proptest::proptest! {
        #[test]
        fn commands_never_panic_and_accepted_ones_reach_the_servo(radians in proptest::num::f64::ANY) {
            let arm = ArmDescription::aloha_follower();
            for joint in arm.joints() {
                if let Ok(pulses) = joint.goal_pulses(radians) {
                    proptest::prop_assert!(joint.pulse_reach().contains(&pulses));
                    proptest::prop_assert!((joint.min_radians..=joint.max_radians).contains(&radians));
                }
                let _ = joint.gripper_goal_pulses(radians);
            }
        }

        #[test]
        fn any_text_is_refused_or_accepted_without_panicking(text in "\\PC{0,200}") {
            let _ = ArmDescription::from_toml_str(&text);
        }
    }

    #[test]
    fn other_structural_errors() {
        let baud = aloha_with("baud_rate = 1000000", "baud_rate = 1500000");
        assert!(matches!(
            ArmDescription::from_toml_str(&baud),
            Err(ArmError::UnsupportedBaudRate { .. })
        ));
        let mode = aloha_with(
            "operating_mode = \"current_based_position\"",
            "operating_mode = \"torque\"",
        );
        assert!(matches!(
            ArmDescription::from_toml_str(&mode),
            Err(ArmError::UnknownOperatingMode { .. })
        ));
        let name = aloha_with("name = \"elbow\"", "name = \"shoulder\"");
        assert!(matches!(
            ArmDescription::from_toml_str(&name),
            Err(ArmError::DuplicateJointName { .. })
        ));
        let no_joints = "name = \"empty\"\nbaud_rate = 1000000\n";
        assert!(matches!(
            ArmDescription::from_toml_str(no_joints),
            Err(ArmError::JointCount { count: 0 })
        ));
        let aloha = ArmDescription::aloha_follower();
        let many: Vec<Joint> = (0..17)
            .map(|i| Joint {
                name: format!("j{i}"),
                id: i,
                ..aloha.joints()[0].clone()
            })
            .collect();
        assert!(matches!(
            ArmDescription::new("many", 1_000_000, many, vec![]),
            Err(ArmError::JointCount { count: 17 })
        ));
        let missing = std::env::temp_dir().join("midmoe-no-such-arm.toml");
        assert!(matches!(
            ArmDescription::from_path(&missing),
            Err(ArmError::Io { .. })
        ));
    }
}
