#!/usr/bin/env python3
"""Golden ViperX-300s forward kinematics for models/tests/geometry.rs, computed by the
official `modern_robotics` package (FKinSpace, the textbook's space-frame product of
exponentials) from policy.md's M and screw axes (interbotix mr_descriptions.py, vx300s).

Writes models/tests/golden/vx300s_fk.json (committed; CI never runs this script).

    python3 -m venv /tmp/mrvenv
    /tmp/mrvenv/bin/pip install modern_robotics numpy
    /tmp/mrvenv/bin/python scripts/golden/make_fk_goldens.py     # from the repo root

Joint vectors: zero (T = M), single joints at ±π/2, ALOHA's start pose (ACT's constants.py
START_ARM_POSE), the vx300s sleep pose (sleep_positions of ALOHA's vx300s motor config), and
8 random ones drawn uniformly within the vx300s joint limits (the MuJoCo vx300s model's joint
ranges, rounded inwards to 0.01 rad) from a seeded numpy generator. Floats are written with repr, which
round-trips f64 exactly.
"""

import json
import math
import os
import sys

import modern_robotics as mr
import numpy as np

M = np.array([[1.0, 0.0, 0.0, 0.536494],
              [0.0, 1.0, 0.0, 0.0],
              [0.0, 0.0, 1.0, 0.42705],
              [0.0, 0.0, 0.0, 1.0]])
SLIST = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                  [0.0, 1.0, 0.0, -0.12705, 0.0, 0.0],
                  [0.0, 1.0, 0.0, -0.42705, 0.0, 0.05955],
                  [1.0, 0.0, 0.0, 0.0, 0.42705, 0.0],
                  [0.0, 1.0, 0.0, -0.42705, 0.0, 0.35955],
                  [1.0, 0.0, 0.0, 0.0, 0.42705, 0.0]]).T

# (lower, upper) radians: waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate.
LIMITS = [(-3.14, 3.14), (-1.85, 1.25), (-1.76, 1.60), (-3.14, 3.14), (-1.86, 2.23), (-3.14, 3.14)]

h = math.pi / 2
NAMED = [
    ("zero", [0.0] * 6),
    ("waist +pi/2", [h, 0, 0, 0, 0, 0]),
    ("shoulder -pi/2", [0, -h, 0, 0, 0, 0]),
    ("elbow +pi/2", [0, 0, h, 0, 0, 0]),
    ("forearm_roll +pi/2", [0, 0, 0, h, 0, 0]),
    ("wrist_angle +pi/2", [0, 0, 0, 0, h, 0]),
    ("wrist_rotate -pi/2", [0, 0, 0, 0, 0, -h]),
    ("aloha start pose", [0.0, -0.96, 1.16, 0.0, -0.3, 0.0]),
    ("vx300s sleep pose", [0.0, -1.85, 1.55, 0.0, 0.8, 0.0]),
]


def main():
    rng = np.random.default_rng(6)
    cases = [(name, [float(v) for v in q]) for name, q in NAMED]
    for i in range(8):
        q = [float(rng.uniform(lo, hi)) for lo, hi in LIMITS]
        cases.append((f"random {i}", q))
    out = {
        "source": "modern_robotics.FKinSpace(M, Slist, thetalist), policy.md vx300s",
        "modern_robotics_version": getattr(mr, "__version__", "unknown"),
        "numpy_version": np.__version__,
        "cases": [
            {"name": name, "joints": q, "T": mr.FKinSpace(M, SLIST, np.array(q)).tolist()}
            for name, q in cases
        ],
    }
    path = os.path.join("models", "tests", "golden", "vx300s_fk.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)
    print(f"wrote {path}: {len(cases)} cases", file=sys.stderr)


if __name__ == "__main__":
    main()
