//! Per-joint limits and the safety layer's timing settings.

use std::time::Duration;

use firmware_bridge::arm::{ArmDescription, MAX_JOINTS};
use serde::Deserialize;

use super::SafetyError;

/// Where one joint may be commanded, in action units (radians; normalised for a gripper).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct JointLimit {
    /// Lowest command, action units.
    pub min: f32,
    /// Highest command, action units.
    pub max: f32,
    /// Largest change of the command from one write to the next.
    pub max_step: f32,
}

impl JointLimit {
    pub(super) fn check(&self, joint: usize) -> Result<(), SafetyError> {
        let finite = self.min.is_finite() && self.max.is_finite() && self.max_step.is_finite();
        if finite && self.min < self.max && self.max_step > 0.0 {
            Ok(())
        } else {
            Err(SafetyError::BadLimit { joint })
        }
    }

    /// `value` moved inside `[min, max]` (`max`/`min`, not `clamp`: no panic path).
    pub(super) fn clamp(&self, value: f32) -> f32 {
        value.max(self.min).min(self.max)
    }
}

/// When the safety layer stops trusting the reads and the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyConfig {
    /// Consecutive ticks with a failed or incomplete state read after which the arm is no
    /// longer commanded (the servos keep their last goal) until a valid read arrives.
    pub max_failed_reads: u32,
    /// No fresh chunk for this long → hold (write nothing; the servos keep the last goal).
    pub hold_after_ns: u64,
    /// No fresh chunk for this long → torque off, latched (0 = never).
    pub torque_off_after_ns: u64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            max_failed_reads: 3,
            hold_after_ns: Duration::from_millis(200).as_nanos() as u64,
            torque_off_after_ns: Duration::from_secs(1).as_nanos() as u64,
        }
    }
}

/// Limits for one arm in action order: each joint's `[min_radians, max_radians]`, the
/// gripper joint (`gripper.is_some()`) in normalised `[0, 1]` units.
pub fn aloha_limits(
    arm: &ArmDescription,
    max_step_rad: f32,
    gripper_max_step: f32,
) -> Result<Vec<JointLimit>, SafetyError> {
    let joints = arm.joints();
    if joints.len() > MAX_JOINTS {
        return Err(SafetyError::TooManyJoints { got: joints.len() });
    }
    let limits: Vec<JointLimit> = joints
        .iter()
        .map(|joint| match joint.gripper {
            Some(_) => JointLimit {
                min: 0.0,
                max: 1.0,
                max_step: gripper_max_step,
            },
            None => JointLimit {
                min: joint.min_radians as f32,
                max: joint.max_radians as f32,
                max_step: max_step_rad,
            },
        })
        .collect();
    for (joint, limit) in limits.iter().enumerate() {
        limit.check(joint)?;
    }
    Ok(limits)
}
