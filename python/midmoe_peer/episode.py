"""One episode in a fresh lockstep world, on the Rust runtime's threads and clock, in one thread.

The Rust runtime (`runtime::system`) runs a camera thread, one thread per expert, the policy
thread, the control thread and one bus thread per arm on a `LockstepClock`: time moves only
when every thread sleeps, to the earliest wake-up, and threads due at one instant run one at
a time in seat order (buses, cameras, experts, policy, control). Computing takes no
simulated time; each stage publishes its output only once its emulated latency has passed.
`Lockstep` below is that clock for generators: each "thread" yields the time it sleeps
until, and the scheduler resumes the earliest (ties: the lower seat). The threads are the
Rust ones restated, with the defaults of `SystemConfig` and `EmulatedLatency`:

- camera: ticks at start + k*20 ms (50 Hz), renders the world's four cameras there, and
  publishes the set 5 ms later (to the policy and to the experts);
- expert j: at most every 200 ms (5 Hz), on the newest frame it has not seen, publishes its
  embedding 10 ms after it began, stamped with the frame's time;
- policy: whenever a new frame set and a complete joint state are there, takes them and each
  expert's latest output (masked past 500 ms: observation time minus the expert frame's),
  draws the chunk's noise from the run's one `GaussianNoise` stream, and publishes the
  chunk 90 ms after it began, stamped with the frames' time;
- control: ticks at start + 50 ms + k*20 ms; publishes the joint state (the arms' latest
  reads), takes a new chunk into the player, samples the player at the tick's time (blend),
  and passes each arm's target through its safety layer (hold until the first chunk);
- bus (per arm): 0.1 ms after each control tick, writes Goal Position (Sync Write) unless
  holding, then reads Present Position (Sync Read); the read is what the next tick sees.

The world is stepped (`advance`) to a thread's time just before that thread touches it
(renders or a bus cycle), not at every move of the clock as the Rust hook does: goals only
change in bus cycles, physics steps in whole 2 ms steps with the targets last written, and
the world waits for the buses to drain before stepping, so the physics is the same.
"""
from __future__ import annotations

import functools
import heapq
import json
import subprocess
import time
from dataclasses import dataclass, field
from typing import Callable, Generator

import numpy as np

from .joints import ARM_NAMES, JOINTS_PER_ARM, RIG, aloha_limits
from .noise import GaussianNoise
from .playback import ArmSafety, ChunkPlayer

MS = 1_000_000


@functools.cache
def run_defaults() -> dict:
    """The runtime's defaults on the simulated rig as the Rust side has them (`midmoe rig`'s
    `run_defaults`, from `$MIDMOE_BIN`, else the repository's release build)."""
    from .world import DEFAULT_WORLD_BIN
    out = subprocess.run([DEFAULT_WORLD_BIN, "rig", "--rig", RIG.name], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout)["run_defaults"]


def _default(read: Callable[[dict], float | int]):
    return field(default_factory=lambda: read(run_defaults()))


def _ms_to_ns(ms: float) -> int:
    return int(ms * MS)


@dataclass
class RunConfig:
    """The runtime's `SystemConfig` defaults that a lockstep world evaluation runs with."""

    rate_hz: float = RIG.control_rate_hz
    camera_hz: float = _default(lambda d: d["camera_hz"])
    expert_hz: float = _default(lambda d: d["expert_hz"])
    camera_latency_ns: int = _default(lambda d: _ms_to_ns(d["emulated_latency_ms"]["camera"]))
    expert_latency_ns: int = _default(lambda d: _ms_to_ns(d["emulated_latency_ms"]["expert"]))
    policy_latency_ns: int = _default(lambda d: _ms_to_ns(d["emulated_latency_ms"]["policy"]))
    max_age_ns: int = _default(lambda d: _ms_to_ns(d["max_age_ms"]))
    blend: str = "ensemble"
    ensemble_m: float = _default(lambda d: d["ensemble_m"])
    #: The control loop's first tick comes this long after start (`EPOCH_DELAY_NS`).
    epoch_delay_ns: int = _default(lambda d: d["epoch_delay_ns"])
    #: A bus thread looks for its command this long after each control tick.
    bus_offset_ns: int = _default(lambda d: d["bus_offset_ns"])
    #: How long the run may last: the task's limit (8 s for lift) + 2 s, as the evaluator.
    duration_ns: int = 10_000 * MS

    @property
    def period_ns(self) -> int:
        return int(1e9 / self.rate_hz)


class EpisodeOver(Exception):
    """The world's episode has ended (success or time limit): the run stops, as on its flag."""


class Lockstep:
    """A lockstep clock for generator threads (`runtime::lockstep::LockstepClock`)."""

    def __init__(self, now_ns: int):
        self.now = now_ns
        self._heap: list[tuple[int, int]] = []
        self._threads: list[Generator[int, None, None]] = []

    def spawn(self, make: Callable[[], Generator[int, None, None]]) -> None:
        """Takes the next seat and runs the thread up to its first sleep."""
        seat = len(self._threads)
        gen = make()
        self._threads.append(gen)
        self._resume(seat)

    def _resume(self, seat: int) -> None:
        try:
            deadline = next(self._threads[seat])
        except StopIteration:
            return
        heapq.heappush(self._heap, (int(deadline), seat))

    def run(self, until_ns: int) -> None:
        """Resumes threads in (deadline, seat) order until `until_ns` or `EpisodeOver`."""
        while self._heap:
            deadline, seat = heapq.heappop(self._heap)
            if deadline > until_ns:
                return
            self.now = max(self.now, deadline)
            self._resume(seat)


@dataclass
class FrameSet:
    seq: int
    time_ns: int
    frames: list


@dataclass
class ExpertOutput:
    seq: int
    obs_time_ns: int
    embed: object


@dataclass
class JointState:
    seq: int
    time_ns: int
    qpos: np.ndarray
    complete: bool


@dataclass
class ArmRead:
    """An arm's latest bus cycle: values (the last good ones if this read failed)."""

    positions: np.ndarray
    ok: bool
    time_ns: int
    cmd_seq: int


@dataclass
class FirstChunk:
    actions: np.ndarray
    obs_ns: int
    masked: list[bool]
    qpos: np.ndarray


@dataclass
class Probe:
    """Compare's first-chunk probe: observe the frames stamped `obs_ns`, mask as given, stop."""

    obs_ns: int
    masked: list[bool]


class ProbeMismatch(RuntimeError):
    """The peer's timeline cannot give the observation the Rust run used; the text says how."""


@dataclass
class Episode:
    """One episode's threads and the buffers between them (the runtime's triple buffers)."""

    policy: object
    world: object
    buses: list
    initial: list[np.ndarray]
    run_seed: int
    cfg: RunConfig = field(default_factory=RunConfig)
    probe: Probe | None = None

    def __post_init__(self):
        self.clock: Lockstep | None = None
        self.world_ns = -1
        self.frame_set: FrameSet | None = None
        self.experts: list[ExpertOutput | None] = [None] * self.policy.n_experts
        self.joint_state: JointState | None = None
        self.chunk_msg: tuple[int, int, np.ndarray] | None = None
        self.arm_reads: list[ArmRead | None] = [None] * len(self.buses)
        self.arm_cmds: list[tuple[int, str, np.ndarray | None] | None] = [None] * len(self.buses)
        self.noise = GaussianNoise(self.run_seed)
        self.first: FirstChunk | None = None
        self.chunks_published = 0
        self.chunks_taken = 0
        self.masked_uses = [0] * self.policy.n_experts
        self.safety = [ArmSafety(aloha_limits()) for _ in self.buses]
        self.policy_s = 0.0
        self.expert_s = 0.0
        self.ticks = 0

    # -- the world -----------------------------------------------------------------------
    def world_at(self, t_ns: int) -> None:
        """Steps the world to `t_ns` before a thread touches it; ends the run with it."""
        if t_ns > self.world_ns:
            reply = self.world.advance(t_ns)
            self.world_ns = t_ns
            if reply.get("finished"):
                raise EpisodeOver()

    def run(self, start_ns: int) -> None:
        """Runs the threads from `start_ns` until the world's episode ends (or the probe's
        first chunk is computed)."""
        self.clock = Lockstep(start_ns)
        self.start_ns = start_ns
        self.epoch_ns = start_ns + self.cfg.epoch_delay_ns
        for a in range(len(self.buses)):
            self.clock.spawn(lambda a=a: self._bus(a))
        self.clock.spawn(self._camera)
        for j in range(self.policy.n_experts):
            self.clock.spawn(lambda j=j: self._expert(j))
        self.clock.spawn(self._policy)
        self.clock.spawn(self._control)
        try:
            self.clock.run(start_ns + self.cfg.duration_ns)
        except EpisodeOver:
            return
        if self.probe is None:
            # The run's duration is over and the world has not ended its episode: a safety stop.
            self.world.end_episode()

    # -- threads -------------------------------------------------------------------------
    def _camera(self):
        period = int(1e9 / self.cfg.camera_hz)
        start, k, seq = self.clock.now, 0, 0
        while True:
            k += 1
            tick = start + k * period
            yield tick
            self.world_at(self.clock.now)
            _, frames = self.world.frames()
            yield tick + self.cfg.camera_latency_ns
            seq += 1
            self.frame_set = FrameSet(seq, tick, frames)

    def _expert(self, j: int):
        period = int(1e9 / self.cfg.expert_hz) if self.cfg.expert_hz > 0 else 0
        camera = self.policy.expert_camera(j)
        last_frame, next_run, seq = 0, self.clock.now, 0
        while True:
            now = self.clock.now
            if now < next_run:
                yield next_run
                continue
            fs = self.frame_set
            if fs is None or fs.seq == last_frame:
                yield now + MS
                continue
            last_frame, began = fs.seq, now
            t0 = time.perf_counter()
            embed = self.policy.expert_embed(j, fs.frames[camera])
            self.expert_s += time.perf_counter() - t0
            seq += 1
            yield began + self.cfg.expert_latency_ns
            self.experts[j] = ExpertOutput(seq, fs.time_ns, embed)
            next_run = began + period

    def _expert_inputs(self, obs_ns: int) -> tuple[list, list[bool]]:
        """Each expert's latest embedding, or None (masked) past the age bound or if none yet."""
        embeds, masked = [], []
        for j, out in enumerate(self.experts):
            age = None if out is None else max(obs_ns - out.obs_time_ns, 0)
            stale = age is None or age > self.cfg.max_age_ns
            if self.probe is not None:
                if not self.probe.masked[j] and out is None:
                    raise ProbeMismatch(f"the Rust run used expert {j}'s output at {obs_ns} ns, "
                                        f"the peer has none yet")
                stale = bool(self.probe.masked[j])
            masked.append(stale)
            embeds.append(None if stale else out.embed)
            self.masked_uses[j] += int(stale)
        return embeds, masked

    def _policy(self):
        n = self.policy.chunk_len * self.policy.action_dim
        last_frames, seq = 0, 0
        while True:
            now = self.clock.now
            fs, js = self.frame_set, self.joint_state
            if fs is None or fs.seq == last_frames or js is None or not js.complete:
                yield now + MS
                continue
            if self.probe is not None and fs.time_ns != self.probe.obs_ns:
                if fs.time_ns > self.probe.obs_ns:
                    raise ProbeMismatch(f"the Rust first chunk observed frames of "
                                        f"{self.probe.obs_ns} ns; the peer's policy first saw a "
                                        f"complete joint state with frames of {fs.time_ns} ns")
                yield now + MS
                continue
            last_frames, obs, began = fs.seq, fs.time_ns, now
            embeds, masked = self._expert_inputs(obs)
            noise = self.noise.fill(n)
            t0 = time.perf_counter()
            actions = self.policy.chunk(fs.frames, embeds, js.qpos, noise)
            self.policy_s += time.perf_counter() - t0
            if self.first is None:
                self.first = FirstChunk(actions.copy(), obs, masked, js.qpos.copy())
                if self.probe is not None:
                    raise EpisodeOver()
            yield began + self.cfg.policy_latency_ns
            seq += 1
            self.chunk_msg = (seq, obs, actions)
            self.chunks_published += 1

    def _control(self):
        cfg, period = self.cfg, self.cfg.period_ns
        dim = JOINTS_PER_ARM * len(self.buses)
        player = ChunkPlayer(dim, self.policy.chunk_len, period, cfg.blend, cfg.ensemble_m)
        stale_state_ns = 3 * period + cfg.epoch_delay_ns
        last_chunk_seq, joint_seq, last_fresh = 0, 0, None
        arm_seq = [0] * len(self.buses)
        k = 0
        while True:
            k += 1
            now = self.epoch_ns + k * period
            yield now
            self.ticks += 1
            # 1. The arms' latest reads -> the joint state the policy conditions on.
            qpos = np.zeros(dim, dtype=np.float32)
            complete = True
            fresh = []
            for a, r in enumerate(self.arm_reads):
                f = r.ok and now - r.time_ns <= stale_state_ns
                fresh.append(f)
                complete &= f
                qpos[a * JOINTS_PER_ARM:(a + 1) * JOINTS_PER_ARM] = r.positions
            joint_seq += 1
            self.joint_state = JointState(joint_seq, now, qpos, complete)
            # 2. A new chunk joins the player.
            if self.chunk_msg is not None and self.chunk_msg[0] != last_chunk_seq:
                last_chunk_seq = self.chunk_msg[0]
                player.push(*self.chunk_msg)
                self.chunks_taken += 1
            # 3. Playback for this tick's time.
            sampled = player.sample(now)
            if sampled is not None:
                last_fresh = now
            # 4. Safety, then one command per arm.
            for a, r in enumerate(self.arm_reads):
                if r.cmd_seq < arm_seq[a]:
                    continue                      # the bus has not taken the last command
                arm_seq[a] += 1
                if self.chunks_taken == 0:
                    self.arm_cmds[a] = (arm_seq[a], "hold", None)   # warm-up: hold the start pose
                    continue
                sl = slice(a * JOINTS_PER_ARM, (a + 1) * JOINTS_PER_ARM)
                target = None if sampled is None else sampled[0][sl]
                kind, goals = self.safety[a].step(now, r.positions if fresh[a] else None,
                                                  target, last_fresh)
                self.arm_cmds[a] = (arm_seq[a], kind, goals)

    def _bus(self, a: int):
        period = self.cfg.period_ns
        self.arm_reads[a] = ArmRead(self.initial[a].copy(), True, self.clock.now, 0)
        start = self.clock.now + self.cfg.epoch_delay_ns + self.cfg.bus_offset_ns
        k, last_seen = 0, 0
        while True:
            k += 1
            tick = start + k * period
            yield tick
            give_up = tick + period // 2
            while (self.arm_cmds[a] is None or self.arm_cmds[a][0] == last_seen) \
                    and self.clock.now < give_up:
                yield self.clock.now + 100_000
            cmd = self.arm_cmds[a]
            if cmd is None or cmd[0] == last_seen:
                continue
            last_seen = cmd[0]
            began = self.clock.now
            self.world_at(began)
            values = self.buses[a].cycle(cmd[1], cmd[2])
            prev = self.arm_reads[a].positions
            self.arm_reads[a] = ArmRead(prev if values is None else values, values is not None,
                                        began, cmd[0])

    def safety_counts(self) -> dict:
        return {ARM_NAMES[a]: dict(s.counts) for a, s in enumerate(self.safety)}
