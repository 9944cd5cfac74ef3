"""Chunk playback and the per-tick safety bound, as `runtime::chunk` and `runtime::safety` do.

The peer's success rate is only comparable with the runtime's if the arms receive the same
kind of command stream, so these follow the Rust rules closely, in f32:

- **Time alignment.** Step i of a chunk observed at t is the target for t + (i+1)*step;
  between the observation and step 0's time the target is step 0; between step times the
  target is interpolated linearly; a chunk covers t <= now <= t + chunk*step. Steps whose
  time passed while the chunk was computed are never played (sampling is by time).
- **Blend.** `ensemble` (the runtime's default, ACT temporal ensembling): every kept chunk
  that covers now, weight exp(-m*i) with i = 0 the oldest covering one, normalised;
  `none`: the newest covering chunk alone. (The runtime's `crossfade` is not mirrored.)
- **Safety** (`ArmSafety::step`, rules in its order): failed reads (3 in a row: stop), no
  measurement yet, the watchdog (no fresh chunk for 200 ms: hold; 1 s: torque off, latched),
  starved or non-finite target (hold), then clamp into the joint limits and move each joint
  at most `max_step` from the previous write (or, on the first write, from the latest
  measurement), with the Rust ulp nudge so `|cmd - prev| <= max_step` holds in f32.
  Hardware alerts are not mirrored: the DynamixelSDK's Sync Read drops the status error byte.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .joints import JointLimit

F32 = np.float32


class ChunkPlayer:
    """Plays chunks back at control times (`runtime::chunk::ChunkPlayer`, blends none/ensemble)."""

    def __init__(self, dim: int, chunk_len: int, step_ns: int, blend: str = "ensemble",
                 m: float = 0.01, max_chunks: int | None = None):
        if min(dim, chunk_len, step_ns) < 1:
            raise ValueError("dim, chunk_len and step_ns must all be at least 1")
        if blend not in ("none", "ensemble"):
            raise ValueError(f"blend {blend!r}: the peer mirrors 'none' and 'ensemble' only")
        if not math.isfinite(m):
            raise ValueError("ensemble decay m must be finite")
        self.dim, self.chunk_len, self.step_ns = dim, chunk_len, step_ns
        self.blend, self.m = blend, F32(m)
        # The runtime keeps max(chunk, 2) chunks: ensembling needs at least chunk_len.
        self.max_chunks = max_chunks if max_chunks is not None else max(chunk_len, 2)
        if blend == "ensemble" and self.max_chunks < chunk_len:
            raise ValueError(f"ensembling needs max_chunks >= chunk_len ({chunk_len})")
        self.kept: list[tuple[int, int, np.ndarray]] = []   # (seq, obs_ns, [chunk, dim]) oldest first

    def push(self, seq: int, obs_time_ns: int, actions) -> None:
        a = np.asarray(actions, dtype=F32).reshape(-1)
        if a.size != self.chunk_len * self.dim:
            raise ValueError(f"a chunk needs {self.chunk_len * self.dim} values "
                             f"(chunk_len x dim), got {a.size}")
        if self.kept and obs_time_ns < self.kept[-1][1]:
            raise ValueError(f"chunk observed at {obs_time_ns} ns is older than the newest "
                             f"kept chunk ({self.kept[-1][1]} ns)")
        self.kept.append((seq, obs_time_ns, a.reshape(self.chunk_len, self.dim).copy()))
        if len(self.kept) > self.max_chunks:
            self.kept.pop(0)

    def covers(self, obs_ns: int, now_ns: int) -> bool:
        return obs_ns <= now_ns <= obs_ns + self.step_ns * self.chunk_len

    def interpolate(self, obs_ns: int, chunk: np.ndarray, now_ns: int) -> np.ndarray:
        """The chunk's target at `now_ns` (which it covers)."""
        since_step0 = max(now_ns - (obs_ns + self.step_ns), 0)
        index, remainder = divmod(since_step0, self.step_ns)
        if remainder == 0 or index + 1 >= self.chunk_len:
            return chunk[min(index, self.chunk_len - 1)].copy()
        fraction = F32(remainder / self.step_ns)
        a, b = chunk[index], chunk[index + 1]
        return (a + (b - a) * fraction).astype(F32)

    def sample(self, now_ns: int) -> tuple[np.ndarray, int] | None:
        """(target, age of the newest covering chunk's observation) or None when starved."""
        covering = [(obs, c) for _, obs, c in self.kept if self.covers(obs, now_ns)]
        if not covering:
            return None
        newest_obs = covering[-1][0]
        if self.blend == "none":
            return self.interpolate(newest_obs, covering[-1][1], now_ns), now_ns - newest_obs
        out = np.zeros(self.dim, dtype=F32)
        total = F32(0.0)
        for i, (obs, c) in enumerate(covering):
            w = F32(np.exp(-self.m * F32(i)))
            out = (out + w * self.interpolate(obs, c, now_ns)).astype(F32)
            total = F32(total + w)
        return (out / total).astype(F32), now_ns - newest_obs


def rate_limit(frm: np.float32, target: np.float32, limit: JointLimit) -> np.float32:
    """`target` (inside the limits) moved to within max_step of `frm`, exactly in f32."""
    step = limit.max_step
    command = clamp(F32(min(max(target, F32(frm - step)), F32(frm + step))), limit)
    for _ in range(8):
        if abs(F32(command - frm)) <= step:
            return command
        command = np.nextafter(command, F32(-np.inf) if command > frm else F32(np.inf), dtype=F32)
    return F32(frm)


def clamp(value: np.float32, limit: JointLimit) -> np.float32:
    return F32(min(max(F32(value), limit.min), limit.max))


@dataclass
class SafetyConfig:
    """`runtime::safety::SafetyConfig` defaults."""

    max_failed_reads: int = 3
    hold_after_ns: int = 200_000_000
    torque_off_after_ns: int = 1_000_000_000


@dataclass
class ArmSafety:
    """One arm's safety state machine (`runtime::safety::ArmSafety`, without hardware alerts)."""

    limits: tuple[JointLimit, ...]
    cfg: SafetyConfig = field(default_factory=SafetyConfig)
    measured: np.ndarray | None = None
    reference: np.ndarray | None = None
    reference_is_write: bool = False
    consecutive_failed: int = 0
    watch_origin_ns: int | None = None
    torque_off: bool = False
    counts: dict = field(default_factory=dict)

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _valid(self, values) -> bool:
        return values is not None and len(values) == len(self.limits) and \
            bool(np.all(np.isfinite(values)))

    def step(self, now_ns: int, read, target, last_fresh_ns: int | None):
        """One tick. `read`: this arm's measured f32 values, or None for a failed read.
        Returns ("write", goals) / ("hold", None) / ("torque_off", None)."""
        if self.watch_origin_ns is None:
            self.watch_origin_ns = now_ns
        origin = self.watch_origin_ns
        if self._valid(read):
            self.measured = np.asarray(read, dtype=F32).copy()
            self.consecutive_failed = 0
        else:
            self.consecutive_failed += 1
        if self.torque_off:
            return ("torque_off", None)
        if self.consecutive_failed >= self.cfg.max_failed_reads:
            self._count("reads_failed")
            self.reference_is_write = False
            return ("hold", None)
        if self.measured is None:
            self._count("no_state")
            return ("hold", None)
        fresh_ns = origin if last_fresh_ns is None else max(last_fresh_ns, origin)
        age_ns = max(now_ns - fresh_ns, 0)
        if self.cfg.torque_off_after_ns > 0 and age_ns >= self.cfg.torque_off_after_ns:
            self._count("watchdog_torque_off")
            self.torque_off = True
            self.reference_is_write = False
            return ("torque_off", None)
        if age_ns >= self.cfg.hold_after_ns:
            self._count("watchdog_hold")
            return ("hold", None)
        if target is None:
            self._count("starved")
            return ("hold", None)
        if not self._valid(target):
            self._count("non_finite")
            return ("hold", None)
        return ("write", self._write_towards(np.asarray(target, dtype=F32)))

    def _write_towards(self, target: np.ndarray) -> np.ndarray:
        if not self.reference_is_write:
            self.reference = np.array([clamp(m, lim) for m, lim in zip(self.measured, self.limits)],
                                      dtype=F32)
        out = np.empty(len(self.limits), dtype=F32)
        clamped = limited = False
        for j, (wanted, lim) in enumerate(zip(target, self.limits)):
            inside = clamp(wanted, lim)
            clamped |= bool(inside != wanted)
            out[j] = rate_limit(self.reference[j], inside, lim)
            limited |= bool(out[j] != inside)
        if clamped:
            self._count("clamped")
        if limited:
            self._count("rate_limited")
        self.reference = out.copy()
        self.reference_is_write = True
        return out
