"""Train the Mid-Level MoE policy the seed's way (docs/training.md).

    python -m midmoe_train stage1 --config models/configs/sim.toml \\
        --dataset DEMOS --labels LABELS --out runs/sim/stage1
    midmoe weights --model models/configs/sim.toml --weights runs/sim/stage1/experts.safetensors \\
        --dataset DEMOS --out WEIGHTS
    python -m midmoe_train stage2 --config models/configs/sim.toml --dataset DEMOS \\
        --experts runs/sim/stage1/experts.safetensors --weights WEIGHTS --out runs/sim/moe

Each stage is seeded and resumable: rerun the same command and it continues from OUT/state.pt.
OUT gets log.jsonl (one line per step; validation loss every --eval-every steps), loss.png,
state.pt and the exported checkpoint (experts.safetensors / policy.safetensors).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # python/ (midmoe_ref beside us)

from midmoe_ref import config as config_mod  # noqa: E402

from . import data  # noqa: E402


def _common(p: argparse.ArgumentParser, steps: int, lr: float) -> None:
    p.add_argument("--config", required=True, help="model config TOML (models/configs/*.toml)")
    p.add_argument("--dataset", required=True, help="directory of HDF5 episodes (midmoe demos)")
    p.add_argument("--out", required=True, help="run directory (resumed when it has state.pt)")
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=lr)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--val-fraction", type=float, default=0.1, help="episodes held out")
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--checkpoint-every", type=int, default=250)
    p.add_argument("--time-budget-min", type=float, default=None,
                   help="stop (resumably) after this many minutes")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m midmoe_train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="stage", required=True)
    s1 = sub.add_parser("stage1", help="train every expert on its relabelled targets")
    _common(s1, steps=3000, lr=1e-3)
    s1.add_argument("--labels", required=True, help="`midmoe relabel --out` directory")
    s2 = sub.add_parser("stage2", help="train the policy (noise prediction, SC-weighted)")
    _common(s2, steps=6000, lr=3e-4)
    s2.add_argument("--experts", help="stage 1's experts.safetensors")
    s2.add_argument("--weights", help="`midmoe weights --out` directory")
    s2.add_argument("--unweighted", action="store_true", help="every sample weight 1")
    s2.add_argument("--no-experts", action="store_true",
                    help="the plain diffusion-policy baseline (no expert tokens)")
    s2.add_argument("--state-only", action="store_true",
                    help="joints only, no cameras: a check that the recipe learns (not exported)")
    a = ap.parse_args(argv)
    try:
        with open(a.config) as f:
            config_toml = f.read()
        cfg = config_mod.from_dict(__import__("tomllib").loads(config_toml))
    except (OSError, ValueError, KeyError) as e:
        print(f"error: --config {a.config}: {e}", file=sys.stderr)
        return 2
    try:
        if a.stage == "stage1":
            from . import stage1
            result = stage1.run(a, cfg, config_toml)
        else:
            from . import stage2
            result = stage2.run(a, cfg, config_toml)
    except data.DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
