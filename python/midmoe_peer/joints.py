"""The ALOHA follower arm as the Rust runtime drives it, restated for the peer.

The joints, servos, limits, gripper mapping, arms and step bound come from the rig file the
Rust side compiles in (`rig/aloha-sim.toml`, through `midmoe_rig`); the conversions are
firmware_bridge's and `world/src/gripper.rs`'s, restated: the peer must turn pulses into
radians and goals into pulses exactly as the Rust bus thread does, or its qpos (the policy's
input) and its Goal Positions would differ from the runtime's by a rounding.

- A joint angle is `(pulses - 2048) * 2*pi/4096` (offset 0 on every ALOHA joint); the servo
  applies `reverse` (Drive Mode) itself, so there is no sign flip on the host.
- The gripper's command is normalised: 0 closed (0.6197 rad) ... 1 open (1.6214 rad).
- A goal outside a joint's limits is refused (nothing written that cycle), never clamped:
  clamping is the safety layer's job, in f32, before the bus converts in f64.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import midmoe_rig

CENTER_PULSE = 2048
PULSES_PER_REVOLUTION = 4096
RADIANS_PER_PULSE = 2.0 * math.pi / PULSES_PER_REVOLUTION
#: Goal Position's register range (the reach of the non-Position operating modes).
GOAL_POSITION_RANGE = (-1_048_575, 1_048_575)

# Control-table addresses (Dynamixel X series, Protocol 2.0).
ADDR_TORQUE_ENABLE = 64
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_POSITION = 132


@dataclass(frozen=True)
class GripperMapping:
    """Servo angle at command 0 (closed) and 1 (open), rad (the arm's `[arm.joint.gripper]`)."""

    closed_radians: float
    open_radians: float

    def normalized_to_radians(self, normalized: float) -> float | None:
        """The angle for a command in 0..=1, None outside (or NaN): the bus refuses it."""
        if not 0.0 <= normalized <= 1.0:
            return None
        radians = self.closed_radians * (1.0 - normalized) + self.open_radians * normalized
        low, high = sorted((self.closed_radians, self.open_radians))
        return min(max(radians, low), high)

    def radians_to_normalized(self, radians: float) -> float:
        """The command of an angle, not clamped (a measurement may lie outside 0..1)."""
        return (radians - self.closed_radians) / (self.open_radians - self.closed_radians)


@dataclass(frozen=True)
class FingerMapping:
    """gym-aloha's normalised gripper <-> left-finger position, m (the simulated rig's
    `[finger]`, as `FingerMapping::gym_aloha` reads it)."""

    closed_m: float
    open_m: float

    def normalized_to_finger(self, normalized: float) -> float:
        return self.closed_m + normalized * (self.open_m - self.closed_m)

    def finger_to_normalized(self, finger_m: float) -> float:
        return (finger_m - self.closed_m) / (self.open_m - self.closed_m)




@dataclass(frozen=True)
class Joint:
    """One joint's primary servo and its limits, as in the arm description."""

    name: str
    id: int
    min_radians: float
    max_radians: float
    min_pulse: int
    max_pulse: int
    position_mode: bool = True
    gripper: GripperMapping | None = None

    def pulses_to_value(self, pulses: int) -> np.float32:
        """Present Position -> the runtime's f32 joint value (rad, or normalised gripper)."""
        radians = (float(pulses) - CENTER_PULSE) * RADIANS_PER_PULSE
        if self.gripper is not None:
            return np.float32(self.gripper.radians_to_normalized(radians))
        return np.float32(radians)

    def goal_pulses(self, value: float) -> int | None:
        """The Goal Position for an f32 command (rad, or normalised gripper); None where the
        Rust bus refuses it (outside the joint's limits, NaN)."""
        value = float(value)
        if self.gripper is not None:
            value = self.gripper.normalized_to_radians(value)
            if value is None:
                return None
        if not self.min_radians <= value <= self.max_radians:
            return None
        pulses = round_half_away(value / RADIANS_PER_PULSE) + CENTER_PULSE
        low, high = ((self.min_pulse, self.max_pulse) if self.position_mode
                     else GOAL_POSITION_RANGE)
        return pulses if low <= pulses <= high else None


def round_half_away(x: float) -> int:
    """Rust's `control_table::round_to_i32`: halves away from zero (Python's round() goes to even)."""
    return int(x + 0.5) if x >= 0.0 else -int(-x + 0.5)


RIG = midmoe_rig.load(midmoe_rig.ALOHA_SIM)
GYM_ALOHA_FINGER = FingerMapping(RIG.finger["closed_m"], RIG.finger["open_m"])


def _joint(j: dict) -> Joint:
    if j.get("offset_radians", 0.0) != 0.0:
        raise ValueError(f"joint {j['name']}: the peer converts without calibration offsets")
    g = j.get("gripper")
    gripper = GripperMapping(g["closed_radians"], g["open_radians"]) if g else None
    return Joint(j["name"], j["id"], j["min_radians"], j["max_radians"],
                 j.get("min_position_limit", 0), j.get("max_position_limit", 4095),
                 position_mode=j.get("operating_mode", "position") == "position",
                 gripper=gripper)


#: The follower's joints in command order (the policy's per-arm order).
ALOHA_JOINTS: tuple[Joint, ...] = tuple(_joint(j) for j in RIG.arm["joint"])
ALOHA_GRIPPER: GripperMapping = next(j.gripper for j in ALOHA_JOINTS if j.gripper)
#: Shadows (on the shoulder and the elbow) follow their primary through the Secondary ID:
#: pinged at bring-up, never written or read.
ALOHA_SHADOW_IDS = tuple(s["id"] for s in RIG.arm.get("shadow", []))
ALL_IDS = tuple(sorted(tuple(j.id for j in ALOHA_JOINTS) + ALOHA_SHADOW_IDS))
PRIMARY_IDS = tuple(j.id for j in ALOHA_JOINTS)
ARM_NAMES = RIG.arm_names
JOINTS_PER_ARM = len(ALOHA_JOINTS)

#: The runtime's per-tick bound: the rig's degrees as `f32::to_radians` computes it, and the
#: gripper's.
MAX_STEP_RAD = np.float32(RIG.step_bound_joint_deg) * (np.float32(math.pi) / np.float32(180.0))
GRIPPER_MAX_STEP = np.float32(RIG.step_bound_gripper)


@dataclass(frozen=True)
class JointLimit:
    """Where the safety layer may command one joint (f32, action units) and how fast."""

    min: np.float32
    max: np.float32
    max_step: np.float32


def aloha_limits() -> tuple[JointLimit, ...]:
    """`runtime::safety::aloha_limits` for the follower: the description's radians as f32,
    the gripper 0..1."""
    return tuple(
        JointLimit(np.float32(0.0), np.float32(1.0), GRIPPER_MAX_STEP) if j.gripper
        else JointLimit(np.float32(j.min_radians), np.float32(j.max_radians), MAX_STEP_RAD)
        for j in ALOHA_JOINTS)
