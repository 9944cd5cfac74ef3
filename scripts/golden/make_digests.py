#!/usr/bin/env python3
"""Trajectory digests of the committed lift checkpoints: what a restructuring must leave
unchanged (the same motion to the bit).

    python3 scripts/golden/make_digests.py [--check] [--midmoe target/release/midmoe]

Runs, with the kernels' ISA pinned (MIDMOE_ISA=avx2: the fixed kernel rules depend on the
ISA tier, and every machine this project runs on has AVX2), a bare `midmoe run` (lift in
the world on the first evaluation seed, lockstep, the MoE checkpoint) and `midmoe eval
--world lift` on the first five evaluation seeds for both committed checkpoints, clean
episodes only. Writes checkpoints/sim-lift/digests.json, or with --check compares the
digests against it and exits 1 naming every one that moved. Needs the world's Python
(scripts/world-venv.sh) and about 10 minutes in a release build on 2 cores.

tests/cli_world.rs checks the bare run's digest and the baseline's first seed on every CI
run; this script checks them all.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
DIGESTS = os.path.join(ROOT, "checkpoints", "sim-lift", "digests.json")
ISA = "avx2"
FIRST_SEED = 1000000
EPISODES = 5
CHECKPOINTS = {
    "moe": "checkpoints/sim-lift/moe/policy.safetensors",
    "no-experts": "checkpoints/sim-lift/no-experts/policy.safetensors",
}


def run(midmoe: str, args: list[str]) -> str:
    env = dict(os.environ, MIDMOE_ISA=ISA)
    out = subprocess.run([midmoe, *args], cwd=ROOT, env=env, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"midmoe {' '.join(args)} failed ({out.returncode}):\n{out.stdout}\n{out.stderr}")
    return out.stdout


def bare_run_digest(midmoe: str) -> str:
    text = run(midmoe, ["run", "--no-realtime"])
    for line in text.splitlines():
        if line.startswith(f"episode seed {FIRST_SEED}:") and "trajectory " in line:
            return line.split("trajectory ")[1].split(")")[0]
    sys.exit(f"no episode line in the bare run's output:\n{text}")


def eval_digests(midmoe: str) -> dict[str, dict[str, str]]:
    with tempfile.TemporaryDirectory(prefix="midmoe-digests-") as out:
        args = ["eval", "--world", "lift", "--episodes", str(EPISODES), "--seed", str(FIRST_SEED),
                "--realisations", "0", "--out", out]
        for label, path in CHECKPOINTS.items():
            args += ["--weights", path, "--label", label]
        run(midmoe, args)
        digests: dict[str, dict[str, str]] = {}
        for label in CHECKPOINTS:
            digests[label] = {}
            for seed in range(FIRST_SEED, FIRST_SEED + EPISODES):
                with open(os.path.join(out, label, "clean", f"seed_{seed}.json")) as f:
                    digests[label][str(seed)] = json.load(f)["digest"]
        return digests


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare against the committed file")
    ap.add_argument("--midmoe", default=os.path.join(ROOT, "target", "release", "midmoe"))
    a = ap.parse_args()
    if not os.access(a.midmoe, os.X_OK):
        sys.exit(f"{a.midmoe}: no midmoe binary (cargo build --release first)")
    made = {"isa": ISA, "bare_run": bare_run_digest(a.midmoe), "lift": eval_digests(a.midmoe)}
    if not a.check:
        with open(DIGESTS, "w") as f:
            json.dump(made, f, indent=2, sort_keys=True)
            f.write("\n")
        print(f"wrote {DIGESTS}")
        return
    with open(DIGESTS) as f:
        want = json.load(f)
    moved = []
    if made["bare_run"] != want["bare_run"]:
        moved.append(f"bare run: {made['bare_run']} (committed {want['bare_run']})")
    for label, seeds in want["lift"].items():
        for seed, digest in seeds.items():
            got = made["lift"].get(label, {}).get(seed)
            if got != digest:
                moved.append(f"{label} seed {seed}: {got} (committed {digest})")
    if moved:
        sys.exit("trajectory digests moved:\n  " + "\n  ".join(moved))
    n = 1 + sum(len(s) for s in want["lift"].values())
    print(f"all {n} trajectory digests match {os.path.relpath(DIGESTS, ROOT)}")


if __name__ == "__main__":
    main()
