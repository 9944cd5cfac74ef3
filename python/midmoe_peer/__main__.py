"""`python -m midmoe_peer run ...` / `python -m midmoe_peer compare ...` (docs/peer.md)."""
from __future__ import annotations

import argparse
import sys


def camera_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HEIGHTxWIDTH, e.g. 96x128")
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: both sides must be at least 1")
    return h, w


def main(argv=None) -> int:
    from .peer import DEFAULT_WORLD_BIN, FIRST_CHUNK_TOLERANCE

    ap = argparse.ArgumentParser(prog="python -m midmoe_peer", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="N episodes (seeds S, S+1, ...) in fresh lockstep worlds")
    r.add_argument("--checkpoint", required=True, help="policy.safetensors (config in its metadata)")
    r.add_argument("--task", default="lift")
    r.add_argument("--episodes", type=int, required=True)
    r.add_argument("--seed", type=int, required=True, help="the first episode's seed")
    r.add_argument("--out", required=True, help="results: seed_S.json, the world's records, summary.json")
    r.add_argument("--camera-size", type=camera_size, default=(96, 128), help="HxW [96x128]")
    r.add_argument("--world-bin", default=DEFAULT_WORLD_BIN)
    c = sub.add_parser("compare", help="the peer's results against midmoe eval --world's")
    c.add_argument("--midmoe", required=True, help="midmoe's OUT/<label>/clean directory")
    c.add_argument("--peer", required=True, help="the peer's --out directory")
    c.add_argument("--checkpoint", help="for a first-chunk probe (default: the peer's settings.json)")
    c.add_argument("--tolerance", type=float, default=FIRST_CHUNK_TOLERANCE,
                   help=f"largest first-chunk |delta| accepted [{FIRST_CHUNK_TOLERANCE:g}]")
    c.add_argument("--world-bin", default=DEFAULT_WORLD_BIN, help="for a first-chunk probe")
    a = ap.parse_args(argv)
    from . import peer

    return peer.cmd_run(a) if a.cmd == "run" else peer.cmd_compare(a)


if __name__ == "__main__":
    sys.exit(main())
