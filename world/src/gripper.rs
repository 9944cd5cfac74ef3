//! The gripper, written once: the follower's gripper servo angle ⇄ ALOHA's normalised gripper
//! (0 closed … 1 open, `firmware_bridge::arm::GripperMapping`) ⇄ gym-aloha's finger position
//! (the left finger's slide joint; the right finger is its negative).

use firmware_bridge::arm::GripperMapping;

/// gym-aloha's normalised gripper ⇄ finger position (`gym_aloha/constants.py`:
/// PUPPET_GRIPPER_POSITION_CLOSE / _OPEN, and its `normalize_puppet_gripper_position`), as the
/// `aloha-sim` rig's `[finger]` table gives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FingerMapping {
    /// Finger position at normalised 0 (closed), m.
    pub closed_m: f64,
    /// Finger position at normalised 1 (open), m.
    pub open_m: f64,
}

impl FingerMapping {
    /// gym-aloha's puppet (follower) gripper: the `aloha-sim` rig's fingers.
    pub fn gym_aloha() -> Self {
        let finger = midmoe_rig::Rig::aloha_sim()
            .finger()
            .expect("the compiled-in aloha-sim rig has its fingers (midmoe-rig tests it)");
        Self {
            closed_m: finger.closed_m,
            open_m: finger.open_m,
        }
    }

    /// The finger position of a normalised gripper (not clamped: the scene's actuator range
    /// bounds it).
    pub fn normalized_to_finger(&self, normalized: f64) -> f64 {
        self.closed_m + normalized * (self.open_m - self.closed_m)
    }

    /// The normalised gripper of a finger position (not clamped: a measurement may lie
    /// outside 0..=1).
    pub fn finger_to_normalized(&self, finger_m: f64) -> f64 {
        (finger_m - self.closed_m) / (self.open_m - self.closed_m)
    }
}

/// The whole chain for one gripper: servo angle ⇄ normalised ⇄ finger position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperChain {
    /// The servo side (the arm description's gripper joint).
    pub servo: GripperMapping,
    /// The finger side (the scene).
    pub finger: FingerMapping,
}

impl GripperChain {
    /// `servo` (an arm description's gripper mapping) on gym-aloha's fingers.
    pub fn on_gym_aloha(servo: GripperMapping) -> Self {
        Self {
            servo,
            finger: FingerMapping::gym_aloha(),
        }
    }

    /// The finger position a servo angle drives, m.
    pub fn servo_to_finger(&self, radians: f64) -> f64 {
        self.finger
            .normalized_to_finger(self.servo.radians_to_normalized(radians))
    }

    /// The servo angle a finger position reads as, rad (not clamped).
    pub fn finger_to_servo(&self, finger_m: f64) -> f64 {
        let n = self.finger.finger_to_normalized(finger_m);
        self.servo.closed_radians + n * (self.servo.open_radians - self.servo.closed_radians)
    }

    /// Finger travel per servo radian, m/rad: the lever that turns finger force into servo
    /// torque (virtual work) and finger speed into servo speed.
    pub fn lever_m_per_rad(&self) -> f64 {
        (self.finger.open_m - self.finger.closed_m)
            / (self.servo.open_radians - self.servo.closed_radians)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_chain_maps_ends_to_ends_and_back() {
        let arm = firmware_bridge::arm::ArmDescription::aloha_follower();
        let c = GripperChain::on_gym_aloha(arm.joint("gripper").unwrap().gripper.unwrap());
        assert!((c.servo_to_finger(0.6197) - 0.01844).abs() < 1e-12);
        assert!((c.servo_to_finger(1.6214) - 0.058).abs() < 1e-12);
        assert!((c.finger_to_servo(0.01844) - 0.6197).abs() < 1e-12);
        assert!((c.finger_to_servo(0.058) - 1.6214).abs() < 1e-12);
        // gym-aloha's START_ARM_POSE finger (0.02239) is normalised 0.0999 in its own code.
        let n = c.finger.finger_to_normalized(0.02239);
        assert!((n - (0.02239 - 0.01844) / (0.058 - 0.01844)).abs() < 1e-15);
        for i in 0..=20 {
            let rad = 0.5 + f64::from(i) * 0.06;
            let back = c.finger_to_servo(c.servo_to_finger(rad));
            assert!((back - rad).abs() < 1e-12, "{rad} -> {back}");
            let n = f64::from(i) / 20.0;
            let via_servo = c
                .servo
                .normalized_to_radians(n)
                .map(|r| c.servo_to_finger(r));
            let direct = c.finger.normalized_to_finger(n);
            assert!((via_servo.unwrap() - direct).abs() < 1e-12);
        }
        assert!((c.lever_m_per_rad() - 0.03956 / 1.0017).abs() < 1e-9);
    }
}
