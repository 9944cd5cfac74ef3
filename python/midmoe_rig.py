"""The rig description, read from the same TOML files the Rust side compiles in (crate
midmoe-rig, `rig/<name>.toml`): arms, their joints and servos (the `[arm]` table), bases,
cameras and which arm carries each, control rate, per-tick step bound, episode time limits,
a simulated rig's fingers.

`load("aloha-sim")` or `load("aloha-bench")` takes a built-in rig by name, `load(path)` a
file. Nothing here restates a number of the rig; `midmoe rig` prints what the Rust
side read, and the peer's tests check that both agree.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RIG_DIR = Path(__file__).resolve().parents[1] / "rig"
ALOHA_SIM = "aloha-sim"
ALOHA_BENCH = "aloha-bench"
BUILT_IN = (ALOHA_SIM, ALOHA_BENCH)


@dataclass(frozen=True)
class Rig:
    name: str
    control_rate_hz: float
    #: The safety layer's per-tick bound on a joint's command change, degrees.
    step_bound_joint_deg: float
    #: ... and on the gripper's (normalised units).
    step_bound_gripper: float
    #: Episode time limit per task, control ticks.
    episode_steps: dict[str, int]
    #: The arms in the policy's order: {"name", "base": {"position", "yaw_rad" | "yaw_deg"}}.
    arms: tuple[dict[str, Any], ...]
    #: The cameras in the policy's order: {"name", "carried_by", ...}.
    cameras: tuple[dict[str, Any], ...]
    #: The arm each arm is, in firmware_bridge's format ("joint", "shadow" lists).
    arm: dict[str, Any]
    #: A simulated rig's fingers ({"closed_m", "open_m"}: the normalised gripper's 0 and 1 as
    #: the left finger's position, m); None on a real rig.
    finger: dict[str, float] | None = None

    @property
    def joint_vector_width(self) -> int:
        """The policy's joint vector: each arm's joints, arm after arm (ALOHA: 14)."""
        return len(self.arms) * len(self.arm["joint"])

    @property
    def arm_names(self) -> tuple[str, ...]:
        return tuple(a["name"] for a in self.arms)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c["name"] for c in self.cameras)

    @property
    def period_ns(self) -> int:
        """One control tick, ns (as the Rust side truncates 1e9 / rate)."""
        return int(1e9 / self.control_rate_hz)


def path_of(spec: str) -> Path:
    """The file a `--rig NAME|FILE` argument names."""
    if spec in BUILT_IN:
        return RIG_DIR / f"{spec}.toml"
    if "/" not in spec and not spec.endswith(".toml"):
        raise ValueError(f"unknown rig {spec!r}: expected {', '.join(BUILT_IN)} or a path to a "
                         "rig file (.toml)")
    return Path(spec)


def load(spec: str = ALOHA_SIM) -> Rig:
    with open(path_of(spec), "rb") as f:
        d = tomllib.load(f)
    return Rig(name=d["name"], control_rate_hz=float(d["control_rate_hz"]),
               step_bound_joint_deg=float(d["step_bound"]["joint_deg"]),
               step_bound_gripper=float(d["step_bound"]["gripper"]),
               episode_steps=dict(d["episode_steps"]), arms=tuple(d["arms"]),
               cameras=tuple(d["cameras"]), arm=d["arm"], finger=d.get("finger"))
