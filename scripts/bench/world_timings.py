"""Figures of the simulated world on this machine (reported in docs/performance.md, never
asserted): physics step of the lift scene, render time per camera at 120x160 and 480x640
with shadows, reflection and skybox off, and physics-only real-time factor.

    target/world-venv/bin/python scripts/bench/world_timings.py
"""

import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python", "midmoe_world"))
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import physics_server  # noqa: E402


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def main():
    world = physics_server.World()
    world.reset("lift", 0)
    ctrl = list(world.data.ctrl)
    hold = [True] * len(ctrl)
    m, d = world.model, world.data
    for _ in range(200):
        mujoco.mj_step(m, d)
    steps = []
    for _ in range(2000):
        t = time.perf_counter()
        mujoco.mj_step(m, d)
        steps.append(time.perf_counter() - t)
    step_ms = median(steps) * 1e3
    t = time.perf_counter()
    for _ in range(100):
        world.step(ctrl, hold, 10)
    control_ms = (time.perf_counter() - t) / 100 * 1e3
    print(f"physics step (mj_step, lift scene): {step_ms:.3f} ms median over 2000")
    print(f"one 20 ms control step (10 physics steps + state + reward): {control_ms:.2f} ms "
          f"-> physics-only real-time factor {20.0 / control_ms:.1f}x")
    for h, w in ((120, 160), (480, 640)):
        for cam in ("top", "angle", "left_wrist", "right_wrist"):
            world.render(h, w, [cam])  # context and scene set-up
            times = []
            for _ in range(5):
                t = time.perf_counter()
                world.render(h, w, [cam])
                times.append(time.perf_counter() - t)
            print(f"render {cam:>11} at {h}x{w}: {median(times) * 1e3:.0f} ms median of 5")
    world.close_renderers()


if __name__ == "__main__":
    main()
