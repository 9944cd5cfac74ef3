"""The two commands: `run` (episodes in fresh lockstep worlds) and `compare` (with midmoe's).

`run` writes `OUT/seed_S.json` as each episode ends, beside the world's own record
(`OUT/<task>_seedS.json`), and skips seeds already there, so an interrupted evaluation
starts again where it stopped (as `midmoe eval --world` does); `OUT/settings.json` pins what
the directory was made with. `compare` reads both sides' per-episode results.
"""
from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .episode import Episode, Probe, ProbeMismatch, RunConfig
from .stats import intervals_overlap, wilson_interval
from .world import DEFAULT_WORLD_BIN, ArmBus, WorldProcess, WorldSocket, WorldError
from .joints import ARM_NAMES, RIG

TASKS = tuple(RIG.episode_steps)
FIRST_CHUNK_TOLERANCE = 1e-3


def write_json_atomic(path: Path, value) -> None:
    """Through a `.partial` file, so a reader (or a resumed run) never sees half of it."""
    partial = path.with_suffix(path.suffix + ".partial")
    partial.write_text(json.dumps(value, indent=2))
    os.replace(partial, path)


def episode_in_world(policy, task: str, seed: int, run_seed: int, records: Path,
                     camera_size: tuple[int, int], world_bin: str, probe: Probe | None = None):
    """One fresh one-episode world, brought up and run; (Episode, world record or None)."""
    world = WorldProcess(task, seed, records, Path(f"/tmp/peer-{seed}.sock"), camera_size,
                         world_bin)
    sock = buses = None
    try:
        sock = WorldSocket(world.socket_path)
        hello = sock.hello()
        if (hello["task"], hello["seed"], hello["clock"]) != (task, seed, "lockstep"):
            raise WorldError(f"the world says task {hello['task']}, seed {hello['seed']}, clock "
                             f"{hello['clock']}; asked for {task}, {seed}, lockstep")
        if len(hello["cameras"]) != policy.cfg.n_cameras:
            raise WorldError(f"the world has {len(hello['cameras'])} cameras, the model takes "
                             f"{policy.cfg.n_cameras}")
        buses = [ArmBus(name, dev) for name, dev in zip(ARM_NAMES, world.buses)]
        initial = [b.bring_up() for b in buses]
        cfg = RunConfig(duration_ns=RIG.episode_steps[task] * RIG.period_ns + 2000 * 1_000_000)
        ep = Episode(policy, sock, buses, initial, run_seed, cfg, probe)
        ep.run(hello["time_ns"])
    finally:
        for b in buses or []:
            b.close()
        if sock is not None:
            sock.close()
        if probe is None:
            world.wait(timeout_s=60.0)
        world.close()
    if probe is not None:
        return ep, None
    path = records / f"{task}_seed{seed}.json"
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise WorldError(f"seed {seed}: the world's record {path} is missing or unreadable "
                         f"({e}); world output: {world.summary}") from e
    return ep, record


def run_one(policy, task: str, seed: int, out: Path, camera_size, world_bin: str) -> dict:
    """One unperturbed episode (run seed = world seed, as midmoe's clean run) -> its result."""
    wall = time.perf_counter()
    ep, record = episode_in_world(policy, task, seed, seed, out, camera_size, world_bin)
    first = ep.first
    return {
        "seed": seed,
        "run_seed": seed,
        "success": bool(record["success"]),
        "end": record["end"],
        "steps": len(record["measured"]),
        "max_reward": record["max_reward"],
        "chunks": ep.chunks_published,
        "first_chunk": [] if first is None else [float(v) for v in first.actions],
        "first_chunk_obs_ns": None if first is None else first.obs_ns,
        "first_chunk_masked": [] if first is None else [bool(m) for m in first.masked],
        "first_chunk_qpos": [] if first is None else [float(v) for v in first.qpos],
        "masked_uses": ep.masked_uses,
        "safety": ep.safety_counts(),
        "bus": {b.name: {"writes": b.writes, "refused": b.refused, "failed_reads": b.failed_reads}
                for b in ep.buses},
        "record": str(out / f"{task}_seed{seed}.json"),
        "wall_s": time.perf_counter() - wall,
        "render_s": ep.world.render_s,
        "policy_s": ep.policy_s,
        "expert_s": ep.expert_s,
    }


def settings_for(checkpoint: str, task: str, camera_size) -> dict:
    c = RunConfig()
    return {"peer": "midmoe_peer", "checkpoint": os.path.abspath(checkpoint), "task": task,
            "clock": "lockstep", "blend": f"{c.blend} m={c.ensemble_m}",
            "latency_ms": {"camera": c.camera_latency_ns / 1e6, "expert": c.expert_latency_ns / 1e6,
                           "policy": c.policy_latency_ns / 1e6},
            "camera_size": list(camera_size), "precision": "f32", "sigma": 0.0}


def summarise(results: list[dict]) -> dict:
    n = len(results)
    k = sum(1 for r in results if r["success"])
    lo, hi = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "rate": k / n if n else 0.0, "wilson95": [lo, hi],
            "seeds": [r["seed"] for r in results],
            "failed_seeds": [r["seed"] for r in results if not r["success"]]}


def cmd_run(a) -> int:
    from .policy import PeerPolicy

    if a.task not in TASKS:
        print(f"error: unknown task {a.task!r} (tasks: {', '.join(TASKS)})", file=sys.stderr)
        return 2
    if a.episodes < 1:
        print("error: --episodes must be at least 1", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    camera_size = tuple(a.camera_size)
    settings = settings_for(a.checkpoint, a.task, camera_size)
    settings_path = out / "settings.json"
    if settings_path.exists():
        theirs = json.loads(settings_path.read_text())
        if theirs != settings:
            print(f"error: {settings_path} holds episodes of other settings ({theirs}, now "
                  f"{settings}): give another --out or remove it", file=sys.stderr)
            return 2
    else:
        write_json_atomic(settings_path, settings)
    policy = PeerPolicy(a.checkpoint)
    results = []
    seeds = [a.seed + i for i in range(a.episodes)]
    for i, seed in enumerate(seeds):
        path = out / f"seed_{seed}.json"
        if path.exists():
            try:
                r = json.loads(path.read_text())
            except ValueError as e:
                print(f"error: {path}: unreadable result ({e}): remove it to run the episode "
                      f"again", file=sys.stderr)
                return 2
            note = "kept"
        else:
            r = run_one(policy, a.task, seed, out, camera_size, a.world_bin)
            write_json_atomic(path, r)
            note = f"{r['wall_s']:.0f} s"
        results.append(r)
        ok = sum(1 for x in results if x["success"])
        print(f"[{i + 1}/{len(seeds)}] seed {seed}: {'success' if r['success'] else 'failure'} "
              f"in {r['steps']} steps ({note}) - {ok}/{i + 1} succeeded", file=sys.stderr,
              flush=True)
    summary = summarise(results)
    summary.update(checkpoint=settings["checkpoint"], task=a.task)
    write_json_atomic(out / "summary.json", summary)
    lo, hi = summary["wilson95"]
    print(f"peer {a.task}: success {summary['successes']}/{summary['episodes']} = "
          f"{100 * summary['rate']:.1f}% (95% Wilson {100 * lo:.1f}-{100 * hi:.1f}%)"
          + (f"; failed seeds: {' '.join(map(str, summary['failed_seeds']))}"
             if summary["failed_seeds"] else ""))
    return 0


def load_results(directory: Path, what: str) -> dict[int, dict]:
    """Every `seed_S.json` in `directory`, by seed."""
    if not directory.is_dir():
        raise FileNotFoundError(f"{what} {directory}: not a directory")
    out = {}
    for p in sorted(directory.glob("seed_*.json")):
        try:
            r = json.loads(p.read_text())
            out[int(r["seed"])] = r
        except (ValueError, KeyError) as e:
            raise ValueError(f"{what} {p}: not an episode result ({e})") from e
    if not out:
        raise FileNotFoundError(f"{what} {directory}: no seed_S.json episode results")
    return out


def probe_first_chunk(checkpoint: str, task: str, seed: int, run_seed: int, obs_ns: int,
                      masked: list[bool], camera_size,
                      world_bin: str = DEFAULT_WORLD_BIN) -> np.ndarray:
    """The peer's first chunk under the Rust run's observation time and masking: a fresh
    world for `seed`, the peer's timeline up to the first inference, nothing more."""
    from .policy import PeerPolicy

    policy = PeerPolicy(checkpoint)
    with tempfile.TemporaryDirectory(prefix="peer-probe-") as tmp:
        ep, _ = episode_in_world(policy, task, seed, run_seed, Path(tmp), camera_size,
                                 world_bin, Probe(obs_ns, list(masked)))
    if ep.first is None:
        raise RuntimeError(f"seed {seed}: the probe ended without a first chunk")
    return ep.first.actions


def cmd_compare(a) -> int:
    try:
        rust = load_results(Path(a.midmoe), "--midmoe")
        peer = load_results(Path(a.peer), "--peer")
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    common = sorted(set(rust) & set(peer))
    if not common:
        print(f"error: no seed in both: midmoe has {sorted(rust)}, the peer {sorted(peer)}",
              file=sys.stderr)
        return 2
    ok = True
    rates = {}
    for name, res in (("midmoe", rust), ("peer", peer)):
        k = sum(1 for s in common if res[s]["success"])
        lo, hi = wilson_interval(k, len(common))
        rates[name] = (lo, hi)
        print(f"{name:>6}: success {k}/{len(common)} = {100 * k / len(common):.1f}% "
              f"(95% Wilson {100 * lo:.1f}-{100 * hi:.1f}%)")
    overlap = intervals_overlap(rates["midmoe"], rates["peer"])
    ok &= overlap
    print(f"seeds {common[0]}..{common[-1]} ({len(common)} in both); intervals "
          f"{'overlap' if overlap else 'DO NOT overlap'}")
    differ = [s for s in common if rust[s]["success"] != peer[s]["success"]]
    print(f"per-seed outcomes differ on {len(differ)} of {len(common)}"
          + (f": {' '.join(map(str, differ))}" if differ else ""))

    s = common[0]
    r, p = rust[s], peer[s]
    if not r.get("first_chunk"):
        print(f"first chunk: {a.midmoe}/seed_{s}.json has no first_chunk (written by a midmoe "
              f"without it): no first-chunk comparison", file=sys.stderr)
        return 1
    if r.get("run_seed", s) != p.get("run_seed", s):
        print(f"first chunk: run seeds differ (midmoe {r.get('run_seed')}, peer "
              f"{p.get('run_seed')}): the noise would differ", file=sys.stderr)
        return 1
    if r.get("first_chunk_obs_ns") is None:
        print(f"first chunk: {a.midmoe}/seed_{s}.json has a first_chunk but no "
              f"first_chunk_obs_ns: its observation cannot be reproduced", file=sys.stderr)
        return 1
    theirs = np.asarray(r["first_chunk"], dtype=np.float32)
    same_obs = (p.get("first_chunk_obs_ns") == r.get("first_chunk_obs_ns")
                and list(p.get("first_chunk_masked", [])) == list(r.get("first_chunk_masked", [])))
    if same_obs and p.get("first_chunk"):
        ours, source = np.asarray(p["first_chunk"], dtype=np.float32), "the peer run's own"
    else:
        settings_path = Path(a.peer) / "settings.json"
        try:
            settings = json.loads(settings_path.read_text())
        except (OSError, ValueError) as e:
            print(f"error: {settings_path}: {e}; a first-chunk probe needs the peer's settings",
                  file=sys.stderr)
            return 2
        checkpoint = a.checkpoint or settings["checkpoint"]
        task, size = settings.get("task", "lift"), tuple(settings.get("camera_size", [96, 128]))
        print(f"first chunk: the peer run observed {p.get('first_chunk_obs_ns')} ns with masks "
              f"{p.get('first_chunk_masked')}, midmoe {r.get('first_chunk_obs_ns')} ns with "
              f"{r.get('first_chunk_masked')}: probing a fresh world with midmoe's", file=sys.stderr)
        try:
            ours = probe_first_chunk(checkpoint, task, s, int(r.get("run_seed", s)),
                                     int(r["first_chunk_obs_ns"]), r["first_chunk_masked"], size,
                                     a.world_bin)
        except (ProbeMismatch, WorldError) as e:
            print(f"first chunk: the probe cannot reproduce midmoe's observation: {e}",
                  file=sys.stderr)
            return 1
        source = "a probe's"
    if ours.shape != theirs.shape:
        print(f"first chunk: midmoe has {theirs.size} values, the peer {ours.size}", file=sys.stderr)
        return 1
    delta = float(np.max(np.abs(ours.astype(np.float64) - theirs.astype(np.float64))))
    within = math.isfinite(delta) and delta <= a.tolerance
    ok &= within
    print(f"first chunk, seed {s} (observed {r.get('first_chunk_obs_ns')} ns, masked "
          f"{r.get('first_chunk_masked')}; {source}): max |delta| = {delta:.3g} "
          f"({'within' if within else 'OVER'} {a.tolerance:g})")
    return 0 if ok else 1
