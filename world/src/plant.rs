//! The servo plant replaced by MuJoCo's joints: what the world's buses command becomes the
//! scene's position-actuator targets, and the scene's joints become what the servos report.
//!
//! - Goal Position → the joint's actuator target (the arm description's pulse ⇄ radian rule;
//!   the gripper through [`GripperChain`]). A servo with its torque off (or shut down by a
//!   hardware error) switches its actuator off: the joint is free.
//! - Present Position and Velocity ← the joint's qpos and qvel; every servo of a joint (the
//!   shoulder's and elbow's shadows too) reports its joint, as the real pairs do.
//! - Present Current ← the actuator's force through the servo's torque constant (stall
//!   torque / stall current at 12 V: XM540-W270 10.6 N·m / 4.4 A, XM430-W350
//!   4.1 N·m / 2.3 A), shared equally by a joint's servos; the gripper's torque is the two
//!   fingers' forces on the finger-travel lever (virtual work).

use firmware_bridge::arm::{ArmDescription, ServoRole};
use firmware_bridge::control_table::{
    AMPS_PER_CURRENT_UNIT, CENTER_PULSE, RADIANS_PER_PULSE, ServoModel,
};
use firmware_bridge::sim::ServoBus;

use crate::WorldError;
use crate::gripper::GripperChain;
use crate::physics::{ACTUATORS, PhysicsState};

/// The scene's joints per arm before its two fingers.
pub const SCENE_ARM_JOINTS: usize = 6;

/// The indices in `arm` of the joints that drive the scene's six arm joints, in the
/// scene's order: the description's joints other than the gripper, in command order (the
/// rig's arm and gym-aloha's scene list them alike).
pub fn scene_joints(arm: &ArmDescription) -> Result<[usize; SCENE_ARM_JOINTS], WorldError> {
    let indices: Vec<usize> = (0..arm.joints().len())
        .filter(|&i| arm.joints()[i].gripper.is_none())
        .collect();
    indices
        .try_into()
        .map_err(|found: Vec<usize>| WorldError::ArmMismatch {
            arm: arm.name().to_owned(),
            what: format!(
                "{} joints besides the gripper; the scene's arm has {SCENE_ARM_JOINTS}",
                found.len()
            ),
        })
}

/// Actuators (and arm qpos) per arm: six joints, two fingers.
pub const PER_ARM: usize = 8;

/// Torque per ampere at 12 V, N·m/A (stall torque over stall current, ROBOTIS e-manual).
pub fn torque_constant(model: ServoModel) -> f64 {
    match model {
        ServoModel::Xm540W270 => 10.6 / 4.4,
        ServoModel::Xm430W350 => 4.1 / 2.3,
    }
}

#[derive(Debug, Clone)]
struct PlantJoint {
    /// Index in the arm description.
    joint: usize,
    /// Index in this arm's 8 actuators (the gripper drives 6 and 7).
    actuator: usize,
    gripper: bool,
    /// Every servo on the joint, primary first.
    ids: Vec<u8>,
    torque_constant: f64,
}

/// One arm's servos on one arm's slice of the scene.
#[derive(Debug, Clone)]
pub struct ArmPlant {
    arm: ArmDescription,
    /// This arm's first actuator (and qpos) index: 0 left, 8 right.
    first: usize,
    joints: Vec<PlantJoint>,
    gripper: GripperChain,
}

impl ArmPlant {
    /// `arm` driving the scene's actuators `first..first + 8`. The arm must have gym-aloha's
    /// six joints and a gripper.
    pub fn new(arm: &ArmDescription, first: usize) -> Result<Self, WorldError> {
        let mismatch = |what: String| WorldError::ArmMismatch {
            arm: arm.name().to_owned(),
            what,
        };
        let setups = arm.servo_setups();
        let servos_of = |joint: usize| -> Vec<u8> {
            let mut ids: Vec<(bool, u8)> = setups
                .iter()
                .filter(|s| s.joint == joint)
                .map(|s| (s.role != ServoRole::Primary, s.id))
                .collect();
            ids.sort();
            ids.into_iter().map(|(_, id)| id).collect()
        };
        let mut joints = Vec::new();
        for (actuator, joint) in scene_joints(arm)?.into_iter().enumerate() {
            let model = arm.joints()[joint].model;
            joints.push(PlantJoint {
                joint,
                actuator,
                gripper: false,
                ids: servos_of(joint),
                torque_constant: torque_constant(model),
            });
        }
        let gripper_joint = arm
            .joints()
            .iter()
            .position(|j| j.gripper.is_some())
            .ok_or_else(|| mismatch("no gripper joint".into()))?;
        let servo = arm.joints()[gripper_joint]
            .gripper
            .ok_or_else(|| mismatch("no gripper joint".into()))?;
        joints.push(PlantJoint {
            joint: gripper_joint,
            actuator: 6,
            gripper: true,
            ids: servos_of(gripper_joint),
            torque_constant: torque_constant(arm.joints()[gripper_joint].model),
        });
        if arm.joints().len() != joints.len() {
            return Err(mismatch(format!(
                "{} joints; the scene's arm has 6 and a gripper",
                arm.joints().len()
            )));
        }
        Ok(Self {
            arm: arm.clone(),
            first,
            joints,
            gripper: GripperChain::on_gym_aloha(servo),
        })
    }

    /// The gripper chain this arm uses.
    pub fn gripper(&self) -> &GripperChain {
        &self.gripper
    }

    /// Writes this arm's actuator targets and on/off from the servos' Goal Position and
    /// Torque Enable. An actuator whose servo is off keeps `ctrl` as it was.
    pub fn targets(&self, bus: &ServoBus, ctrl: &mut [f64; ACTUATORS], on: &mut [bool; ACTUATORS]) {
        for pj in &self.joints {
            let a = self.first + pj.actuator;
            let primary = pj.ids.first().and_then(|&id| bus.servo(id));
            let Some(servo) = primary.filter(|s| s.torque_enabled()) else {
                on[a] = false;
                if pj.gripper {
                    on[a + 1] = false;
                }
                continue;
            };
            let joint = &self.arm.joints()[pj.joint];
            let radians = joint.pulses_to_radians(servo.goal_position());
            on[a] = true;
            if pj.gripper {
                let finger = self.gripper.servo_to_finger(radians);
                ctrl[a] = finger;
                ctrl[a + 1] = -finger;
                on[a + 1] = true;
            } else {
                ctrl[a] = radians;
            }
        }
    }

    /// Makes every servo of this arm report the scene's state.
    pub fn publish(&self, bus: &mut ServoBus, state: &PhysicsState) {
        for pj in &self.joints {
            let a = self.first + pj.actuator;
            let joint = &self.arm.joints()[pj.joint];
            let (radians, rad_per_s, torque) = if pj.gripper {
                let lever = self.gripper.lever_m_per_rad();
                (
                    self.gripper.finger_to_servo(state.qpos[a]),
                    state.qvel[a] / lever,
                    (state.force[a] - state.force[a + 1]) * lever,
                )
            } else {
                (state.qpos[a], state.qvel[a], state.force[a])
            };
            let pulses =
                (radians - joint.offset_radians) / RADIANS_PER_PULSE + f64::from(CENTER_PULSE);
            let pulses_per_s = rad_per_s / RADIANS_PER_PULSE;
            let shares = pj.ids.len().max(1) as f64;
            let current = torque / pj.torque_constant / shares / AMPS_PER_CURRENT_UNIT;
            for &id in &pj.ids {
                if let Some(servo) = bus.servo_mut(id) {
                    servo.follow(pulses, pulses_per_s, current);
                }
            }
        }
    }

    /// This arm's 7 values of gym-aloha's 14-D joint vector (grippers normalised) from the
    /// scene's qpos.
    pub fn measured(&self, qpos: &[f64]) -> [f64; 7] {
        let o = self.first;
        std::array::from_fn(|i| {
            if i < 6 {
                qpos[o + i]
            } else {
                self.gripper.finger.finger_to_normalized(qpos[o + 6])
            }
        })
    }

    /// This arm's 7 commanded values (grippers normalised) from actuator targets.
    pub fn commanded(&self, ctrl: &[f64; ACTUATORS]) -> [f64; 7] {
        self.measured(ctrl)
    }

    /// The actuator targets for 7 values of gym-aloha's joint vector (grippers normalised).
    pub fn ctrl_from_joint_vector(&self, q: &[f64; 7], ctrl: &mut [f64; ACTUATORS]) {
        let o = self.first;
        ctrl[o..o + 6].copy_from_slice(&q[..6]);
        let finger = self.gripper.finger.normalized_to_finger(q[6]);
        ctrl[o + 6] = finger;
        ctrl[o + 7] = -finger;
    }
}
