"""Tests of the peer's pure parts (PYTHONPATH=python python -m pytest -q python/midmoe_peer).

The rig (joints, servos, limits, step bound) is read from the same file as the Rust side and
checked against what `midmoe rig` (MIDMOE_BIN) says it read; the other constants are checked
against the Rust sources they restate, so a change on the Rust side fails here rather than
silently making the peer a different robot.
No test starts a world or runs an episode's worth of inference. These need only numpy (CI
runs them, scripts/test.sh); the model's split, which needs torch, is test_peer_torch.py.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from midmoe_peer.episode import Episode, Lockstep, RunConfig, MS
import midmoe_rig
from midmoe_peer.joints import (ALL_IDS, ALOHA_GRIPPER, ALOHA_JOINTS, ALOHA_SHADOW_IDS, ARM_NAMES,
                                GRIPPER_MAX_STEP, GYM_ALOHA_FINGER, MAX_STEP_RAD,
                                RADIANS_PER_PULSE, aloha_limits, round_half_away)
from midmoe_peer.noise import GaussianNoise
from midmoe_peer.playback import ArmSafety, ChunkPlayer, rate_limit
from midmoe_peer.stats import intervals_overlap, wilson_interval

REPO = Path(__file__).resolve().parents[2]
F32 = np.float32


def rust(path: str) -> str:
    return (REPO / path).read_text()


# -- noise ---------------------------------------------------------------------------------
# SplitMix64's published first outputs for seed 0.
SPLITMIX64_SEED0 = [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]


def test_splitmix64_gives_the_published_stream_and_the_rust_constants():
    g = GaussianNoise(0)
    assert [g.next_u64() for _ in range(3)] == SPLITMIX64_SEED0
    src = rust("models/src/ddim/noise.rs").replace("_", "")
    for const in ("0x9E3779B97F4A7C15", "0xBF58476D1CE4E5B9", "0x94D049BB133111EB"):
        assert const in src, f"{const} no longer in models/src/ddim/noise.rs"
    assert "(z >> 30)" in src and "(z >> 27)" in src and "z ^ (z >> 31)" in src


def test_gaussian_is_box_muller_cosine_first_with_the_sine_as_spare():
    u1 = ((SPLITMIX64_SEED0[0] >> 11) + 1) / 2.0 ** 53
    u2 = ((SPLITMIX64_SEED0[1] >> 11) + 1) / 2.0 ** 53
    r = math.sqrt(-2.0 * math.log(u1))
    expected = [r * math.cos(2 * math.pi * u2), r * math.sin(2 * math.pi * u2)]
    g = GaussianNoise(0)
    assert [g.next_gaussian(), g.next_gaussian()] == expected
    # Rounded to f32 once, as `as f32`.
    assert GaussianNoise(0).fill(2).tolist() == [float(F32(v)) for v in expected]
    assert GaussianNoise(0).fill(2).dtype == np.float32


def test_the_stream_is_one_across_chunks_even_at_an_odd_split():
    whole = GaussianNoise(1000000).fill(3 * 280)
    g = GaussianNoise(1000000)
    parts = np.concatenate([g.fill(280), g.fill(280), g.fill(280)])
    assert np.array_equal(whole, parts)
    g = GaussianNoise(7)
    odd = np.concatenate([g.fill(3), g.fill(5)])          # the spare crosses the boundary
    assert np.array_equal(odd, GaussianNoise(7).fill(8))
    assert not np.array_equal(GaussianNoise(8).fill(8), odd)
    with pytest.raises(ValueError):
        GaussianNoise(-1)


# -- Wilson ----------------------------------------------------------------------------------
def test_wilson_interval_matches_the_textbook_values():
    close = lambda a, b: abs(a[0] - b[0]) < 1e-4 and abs(a[1] - b[1]) < 1e-4
    assert close(wilson_interval(40, 50), (0.6696, 0.8876))
    assert close(wilson_interval(0, 10), (0.0, 0.2775))
    assert close(wilson_interval(10, 10), (0.7225, 1.0))
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert "1.959_963_984_540_054" in rust("eval/src/success.rs")
    assert intervals_overlap((0.1, 0.5), (0.5, 0.9))
    assert not intervals_overlap((0.1, 0.4), (0.5, 0.9))


# -- joints and gripper ------------------------------------------------------------------------
def servo_to_finger(radians: float) -> float:
    return GYM_ALOHA_FINGER.normalized_to_finger(ALOHA_GRIPPER.radians_to_normalized(radians))


def test_the_gripper_chain_maps_ends_to_ends_as_gripper_rs_tests():
    assert abs(servo_to_finger(0.6197) - 0.01844) < 1e-12
    assert abs(servo_to_finger(1.6214) - 0.058) < 1e-12
    lever = (GYM_ALOHA_FINGER.open_m - GYM_ALOHA_FINGER.closed_m) / (
        ALOHA_GRIPPER.open_radians - ALOHA_GRIPPER.closed_radians)
    assert abs(lever - 0.03956 / 1.0017) < 1e-9
    for i in range(21):
        n = i / 20
        assert abs(servo_to_finger(ALOHA_GRIPPER.normalized_to_radians(n))
                   - GYM_ALOHA_FINGER.normalized_to_finger(n)) < 1e-12
    assert ALOHA_GRIPPER.normalized_to_radians(1.0) == 1.6214
    assert ALOHA_GRIPPER.normalized_to_radians(1.0001) is None
    assert ALOHA_GRIPPER.normalized_to_radians(float("nan")) is None


def midmoe_rig_json(spec: str) -> dict:
    """What the Rust side read from the rig (`midmoe rig --rig SPEC`)."""
    path = os.environ.get("MIDMOE_BIN")
    assert path, "MIDMOE_BIN must name the midmoe binary (scripts/test.sh sets it)"
    assert os.access(path, os.X_OK), f"MIDMOE_BIN={path} is not an executable"
    out = subprocess.run([path, "rig", "--rig", spec], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


@pytest.mark.parametrize("spec", midmoe_rig.BUILT_IN)
def test_python_reads_each_rig_as_the_rust_side_does(spec):
    rust_rig, rig = midmoe_rig_json(spec), midmoe_rig.load(spec)
    assert rust_rig["name"] == rig.name == spec
    assert rust_rig["control_rate_hz"] == rig.control_rate_hz
    assert rust_rig["period_ns"] == rig.period_ns
    assert rust_rig["episode_steps"] == rig.episode_steps
    assert [a["name"] for a in rust_rig["arms"]] == list(rig.arm_names)
    assert [c["name"] for c in rust_rig["cameras"]] == list(rig.camera_names)
    assert [c["carried_by"] for c in rust_rig["cameras"]] == [c["carried_by"] for c in rig.cameras]
    bound = rust_rig["step_bound"]
    assert (bound["joint_deg"], bound["gripper"]) == (rig.step_bound_joint_deg,
                                                       F32(rig.step_bound_gripper))
    assert rust_rig["finger"] == rig.finger
    assert rust_rig["joint_vector_width"] == rig.joint_vector_width


def test_the_run_s_defaults_are_the_runtime_s_in_nanoseconds():
    d = midmoe_rig_json(midmoe_rig.ALOHA_SIM)["run_defaults"]
    c = RunConfig()
    assert (c.camera_hz, c.expert_hz) == (d["camera_hz"], d["expert_hz"])
    latency = d["emulated_latency_ms"]
    assert (c.camera_latency_ns, c.expert_latency_ns, c.policy_latency_ns) == (
        latency["camera"] * MS, latency["expert"] * MS, latency["policy"] * MS)
    assert c.max_age_ns == d["max_age_ms"] * MS
    assert F32(c.ensemble_m) == F32(0.01) and c.ensemble_m == d["ensemble_m"]
    assert (c.epoch_delay_ns, c.bus_offset_ns) == (d["epoch_delay_ns"], d["bus_offset_ns"])
    assert c.period_ns == midmoe_rig.load(midmoe_rig.ALOHA_SIM).period_ns


def test_the_simulated_rig_has_fingers_and_the_bench_none():
    assert midmoe_rig.load(midmoe_rig.ALOHA_BENCH).finger is None
    assert (GYM_ALOHA_FINGER.closed_m, GYM_ALOHA_FINGER.open_m) == (
        midmoe_rig_json(midmoe_rig.ALOHA_SIM)["finger"]["closed_m"],
        midmoe_rig_json(midmoe_rig.ALOHA_SIM)["finger"]["open_m"])


def test_the_peer_s_arm_is_the_rust_side_s():
    rust_rig = midmoe_rig_json(midmoe_rig.ALOHA_SIM)
    arm = rust_rig["arm"]
    assert [j["name"] for j in arm["joints"]] == [j.name for j in ALOHA_JOINTS]
    for r, j in zip(arm["joints"], ALOHA_JOINTS):
        assert r["id"] == j.id, j.name
        assert (r["min_radians"], r["max_radians"]) == (j.min_radians, j.max_radians), j.name
        assert (r["min_position_limit"], r["max_position_limit"]) == (j.min_pulse, j.max_pulse)
        assert (r["operating_mode"] == "position") == j.position_mode, j.name
        assert r["offset_radians"] == 0.0, j.name
        g = r["gripper"]
        assert (g and (g["closed_radians"], g["open_radians"])) == (
            j.gripper and (j.gripper.closed_radians, j.gripper.open_radians)), j.name
    assert tuple(s["id"] for s in arm["shadows"]) == ALOHA_SHADOW_IDS
    assert tuple(arm["all_ids"]) == ALL_IDS
    assert tuple(a["name"] for a in rust_rig["arms"]) == ARM_NAMES
    # The runtime's per-tick bound, as it computes it (f32).
    assert F32(rust_rig["step_bound"]["joint_rad"]) == MAX_STEP_RAD
    assert F32(rust_rig["step_bound"]["gripper"]) == GRIPPER_MAX_STEP


def test_pulses_and_radians_convert_as_the_bus_does():
    waist, shoulder, gripper = ALOHA_JOINTS[0], ALOHA_JOINTS[1], ALOHA_JOINTS[6]
    assert waist.goal_pulses(0.0) == 2048 and waist.pulses_to_value(2048) == 0.0
    # gym-aloha's START_ARM_POSE as the world's buses report it (its episode records).
    assert shoulder.goal_pulses(-0.96) == 1422
    assert shoulder.pulses_to_value(1422) == F32(-0.9602719732164113)
    start_finger_norm = GYM_ALOHA_FINGER.finger_to_normalized(0.02239)
    start_servo = ALOHA_GRIPPER.closed_radians + start_finger_norm * (
        ALOHA_GRIPPER.open_radians - ALOHA_GRIPPER.closed_radians)
    pulses = round_half_away(start_servo / RADIANS_PER_PULSE) + 2048
    assert pulses == 2517 and gripper.pulses_to_value(2517) == F32(0.09956772438690788)
    # Halves round away from zero (Python's round() would go to even).
    assert round_half_away(2.5) == 3 and round_half_away(-2.5) == -3 and round(2.5) == 2
    # Refused, never clamped: outside the limits, a gripper outside 0..1, NaN.
    assert shoulder.goal_pulses(1.26) is None and shoulder.goal_pulses(float("nan")) is None
    assert gripper.goal_pulses(1.01) is None and gripper.goal_pulses(0.5) is not None
    assert waist.goal_pulses(3.1405) is None      # 4096 is past the one-turn range


def test_the_step_bound_is_five_degrees_in_f32():
    assert MAX_STEP_RAD.dtype == np.float32
    assert MAX_STEP_RAD == F32(5.0) * (F32(math.pi) / F32(180.0))
    assert abs(float(MAX_STEP_RAD) - math.radians(5)) < 1e-7
    limits = aloha_limits()
    assert (limits[6].min, limits[6].max, limits[6].max_step) == (0.0, 1.0, F32(0.1))
    assert limits[1].min == F32(-1.85004)


# -- chunk alignment and blend -------------------------------------------------------------------
def at(p: ChunkPlayer, now: int):
    s = p.sample(now)
    return None if s is None else float(s[0][0])


def test_step_i_is_for_obs_plus_i_plus_one_steps_interpolated_between():
    p = ChunkPlayer(1, 3, 10, "none")
    p.push(1, 100, [1.0, 2.0, 3.0])
    assert at(p, 99) is None
    assert at(p, 100) == 1.0 and at(p, 110) == 1.0     # before step 0's time: step 0
    assert at(p, 115) == 1.5 and at(p, 120) == 2.0 and at(p, 130) == 3.0
    assert at(p, 131) is None                           # covers obs .. obs + 3 steps
    assert p.sample(125)[1] == 25                       # the age of the observation


def test_the_runtime_timeline_plays_each_chunk_half_way_between_steps():
    # Observations on camera ticks (0 mod 20 ms), control ticks at 10 mod 20 ms: the chunk
    # observed at 60 ms, first played at 170 ms, gives the mean of its steps 4 and 5.
    chunk = np.arange(20 * 14, dtype=F32)
    p = ChunkPlayer(14, 20, 20 * MS, "ensemble")
    p.push(1, 60 * MS, chunk)
    out, age = p.sample(170 * MS)
    assert np.array_equal(out, (chunk.reshape(20, 14)[4] + chunk.reshape(20, 14)[5]) / 2)
    assert age == 110 * MS


def test_ensemble_weights_the_oldest_covering_chunk_most():
    m = 0.01
    p = ChunkPlayer(1, 10, 10, "ensemble", m)
    p.push(1, 0, [0.0] * 10)
    p.push(2, 10, [1.0] * 10)
    w = math.exp(-m)
    assert abs(at(p, 20) - w / (1 + w)) < 1e-6
    assert at(p, 101) == 1.0                            # only the newer one covers 101
    n = ChunkPlayer(1, 10, 10, "none")
    n.push(1, 0, [0.0] * 10)
    n.push(2, 10, [1.0] * 10)
    assert at(n, 20) == 1.0


def test_the_player_keeps_the_newest_chunks_and_refuses_bad_ones():
    p = ChunkPlayer(1, 2, 10, "none", max_chunks=3)
    for seq in range(5):
        p.push(seq, seq * 100, [float(seq)] * 2)
    assert [k[0] for k in p.kept] == [2, 3, 4]
    assert at(p, 200) == 2.0 and at(p, 100) is None
    with pytest.raises(ValueError, match="older"):
        p.push(9, 50, [0.0, 0.0])
    with pytest.raises(ValueError, match="needs 2"):
        p.push(9, 900, [0.0])
    with pytest.raises(ValueError):
        ChunkPlayer(1, 10, 10, "crossfade")
    with pytest.raises(ValueError):
        ChunkPlayer(1, 10, 10, "ensemble", max_chunks=5)


# -- safety ----------------------------------------------------------------------------------------
def test_rate_limit_holds_exactly_in_f32():
    rng = np.random.default_rng(0)
    lim = aloha_limits()[0]
    for _ in range(2000):
        frm, target = (F32(v) for v in rng.uniform(-3.1, 3.1, 2))
        cmd = rate_limit(frm, target, lim)
        assert abs(F32(cmd - frm)) <= lim.max_step
        assert lim.min <= cmd <= lim.max
        if abs(float(target) - float(frm)) < 0.05:
            assert cmd == target


def safety_arm():
    return ArmSafety(aloha_limits())


def test_the_first_write_moves_from_the_measurement_then_from_the_last_write():
    s = safety_arm()
    meas = np.zeros(7, dtype=F32)
    meas[6] = 0.5
    target = np.array([1, 0, 0, 0, 0, 0, 1.5], dtype=F32)     # gripper past its limit
    kind, goals = s.step(0, meas, target, 0)
    assert kind == "write"
    assert goals[0] == MAX_STEP_RAD
    # 0.5 + 0.1 rounds to an f32 0.1000000238 away: nudged down an ulp, to the largest
    # value within the bound, as the Rust layer's rate_limit does.
    step = F32(0.1)
    assert F32(goals[6] - F32(0.5)) <= step < F32(np.nextafter(goals[6], F32(1)) - F32(0.5))
    first = goals.copy()
    kind, goals = s.step(20 * MS, meas, target, 20 * MS)
    assert goals[0] == F32(MAX_STEP_RAD + MAX_STEP_RAD)
    assert F32(goals[6] - first[6]) <= step and goals[6] > first[6] + F32(0.099)
    assert s.counts["clamped"] == 2 and s.counts["rate_limited"] == 2


def test_watchdog_failed_reads_and_starvation_hold():
    s = safety_arm()
    meas = np.zeros(7, dtype=F32)
    tgt = np.zeros(7, dtype=F32)
    assert s.step(0, None, tgt, 0)[0] == "hold"                 # no measurement yet
    assert s.step(20 * MS, meas, None, 0)[0] == "hold"          # starved
    assert s.step(40 * MS, meas, tgt, 40 * MS)[0] == "write"
    assert s.step(240 * MS, meas, tgt, 40 * MS)[0] == "hold"    # 200 ms without a fresh chunk
    for t in (260, 280):
        assert s.step(t * MS, None, tgt, t * MS)[0] == "write"  # carries on from the last read
    assert s.step(300 * MS, None, tgt, 300 * MS)[0] == "hold"   # third failed read: stopped
    assert s.step(320 * MS, meas, tgt, 320 * MS)[0] == "write"
    assert s.step(1400 * MS, meas, tgt, 320 * MS)[0] == "torque_off"
    assert s.step(1420 * MS, meas, tgt, 1420 * MS)[0] == "torque_off"   # latched
    bad = tgt.copy()
    bad[0] = np.nan
    s2 = safety_arm()
    assert s2.step(0, meas, bad, 0)[0] == "hold"


# -- the clock and the runtime's timeline ---------------------------------------------------------
def test_lockstep_runs_the_earliest_then_the_lower_seat():
    clock, log = Lockstep(0), []

    def thread(name, times):
        def gen():
            for t in times:
                yield t
                log.append((clock.now, name))
        return gen

    clock.spawn(thread("a", [10, 30]))
    clock.spawn(thread("b", [10, 20]))
    clock.spawn(thread("c", [5]))
    clock.run(100)
    assert log == [(5, "c"), (10, "a"), (10, "b"), (20, "b"), (30, "a")]


class FakeWorld:
    """Time stamps only: advance, frames, end_episode."""

    def __init__(self, finish_ns):
        self.finish_ns, self.frames_at, self.advanced, self.now = finish_ns, [], [], 0
        self.render_s = 0.0

    def advance(self, t):
        self.advanced.append(t)
        self.now = t
        return {"finished": t >= self.finish_ns}

    def frames(self):
        self.frames_at.append(self.now)
        return {}, [np.full((2, 2, 3), len(self.frames_at), np.uint8) for _ in range(4)]

    def end_episode(self):
        return {}


class FakePolicy:
    n_experts, chunk_len, action_dim = 2, 20, 14

    def __init__(self):
        self.calls = []

    def expert_camera(self, j):
        return 0

    def expert_embed(self, j, frame):
        return int(frame[0, 0, 0])                          # which frame set it saw

    def chunk(self, frames, embeds, qpos, noise):
        self.calls.append((int(frames[0][0, 0, 0]), list(embeds), noise[:2].copy()))
        return np.tile(qpos, self.chunk_len).astype(F32)


class FakeBus:
    def __init__(self, name, start):
        self.name, self.start, self.cycles = name, start, []

    def cycle(self, kind, goals):
        self.cycles.append(kind)
        return self.start


def run_fake(cfg: RunConfig, finish_ns=600 * MS):
    start = np.array([0, -0.96, 1.16, 0, -0.3, 0, 0.1], dtype=F32)
    world, policy = FakeWorld(finish_ns), FakePolicy()
    buses = [FakeBus("left", start), FakeBus("right", start)]
    ep = Episode(policy, world, buses, [start, start], 1000000, cfg)
    ep.run(0)
    return ep, world, policy, buses


def test_the_episode_follows_the_runtimes_lockstep_timeline():
    ep, world, policy, buses = run_fake(RunConfig())
    # Camera ticks every 20 ms from 20 ms.
    assert world.frames_at[:3] == [20 * MS, 40 * MS, 60 * MS]
    # The first inference: first complete joint state at the 70 ms tick, frames of 60 ms
    # (set 3), experts' outputs from the 20 ms frames (set 1), 40 ms old: not masked.
    assert ep.first.obs_ns == 60 * MS and ep.first.masked == [False, False]
    assert policy.calls[0][:2] == (3, [1, 1])
    # Its noise: the first values of GaussianNoise(run seed).
    assert np.array_equal(policy.calls[0][2], GaussianNoise(1000000).fill(2))
    # Each next chunk begins when the last is published (90 ms later), on the newest set:
    # 161 ms sees the 140 ms frames (set 7), 251 ms the 240 ms frames (set 12).
    assert [c[0] for c in policy.calls[1:3]] == [7, 12]
    # Hold (warm-up) until the first chunk (published at 161 ms) reaches the 170 ms tick.
    assert buses[0].cycles[:5] == ["hold"] * 5 and buses[0].cycles[5] == "write"
    # Bus cycles step the world 0.1 ms after each control tick.
    assert 170 * MS + 100_000 in world.advanced
    assert ep.chunks_published >= 5


def test_an_expert_older_than_the_bound_is_masked():
    ep, _, policy, _ = run_fake(RunConfig(expert_hz=1.0), finish_ns=1200 * MS)
    masked_obs = [c for c in policy.calls if c[1] == [None, None]]
    assert masked_obs, "an expert run once a second must be masked past 500 ms"
    assert ep.masked_uses[0] == len(masked_obs)
