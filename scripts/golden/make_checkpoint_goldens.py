#!/usr/bin/env python3
"""Goldens of a trained checkpoint: PyTorch's de-normalised actions on recorded frames, and
the frames midmoe calibrates its int8 plans on.

    PYTHONPATH=python target/torch-venv/bin/python scripts/golden/make_checkpoint_goldens.py \\
        --checkpoint checkpoints/sim-lift/moe/policy.safetensors --dataset DEMOS

Writes beside the checkpoint:
  parity/frames.npy     u8  [K, cameras, H, W, 3]  held-out (validation) frames, K = 3
  parity/qpos.npy       f32 [K, 14]                their measured joints
  parity/noise.npy      f32 [K, chunk, 14]         the initial DDIM noise (deterministic)
  parity/actions.npy    f32 [K, chunk, 14]         python/midmoe_ref's Policy.act: the chunk
                                                  in joint units, de-normalised (f32 experts)
  parity/manifest.json  episodes, frame indices, versions
  calibration/train_<k>.npy  u8 [cameras, H, W, 3]  8 training frames for `midmoe quantize`
  calibration/held_<k>.npy   u8 [cameras, H, W, 3]  the K held-out frames, one file each

The episodes and frames are chosen from the checkpoint's own record of its training and
validation episodes (`midmoe.trained`), so the held-out frames were never trained on.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
sys.path.insert(0, os.path.join(ROOT, "python"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from midmoe_ref import config as C  # noqa: E402
from midmoe_ref.init import make_tensor  # noqa: E402
from midmoe_ref.model import Policy, make_scheduler  # noqa: E402
from midmoe_train import checkpoint, data  # noqa: E402

HELD_OUT_FRAMES = (0, 120, 220)  # start, mid-grasp, lifted
TRAIN_FRAMES = 8


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--dataset", required=True, help="the HDF5 episodes it was trained on")
    a = ap.parse_args()
    meta = checkpoint.read_metadata(a.checkpoint)
    cfg = C.from_dict(__import__("tomllib").loads(meta[checkpoint.CONFIG_KEY]))
    trained = json.loads(meta[checkpoint.TRAINED_KEY])
    ds = trained["dataset"]
    policy = Policy(cfg)
    policy.load_state_dict(checkpoint.load_tensors(a.checkpoint), strict=True)
    policy.eval()
    here = os.path.dirname(os.path.abspath(a.checkpoint))
    par, cal = os.path.join(here, "parity"), os.path.join(here, "calibration")
    os.makedirs(par, exist_ok=True)
    os.makedirs(cal, exist_ok=True)

    def episode(name):
        return data.load_episode(os.path.join(a.dataset, name + ".hdf5"), cfg.n_cameras,
                                 (cfg.height, cfg.width))

    val = episode(ds["val_episodes"][0])
    k = len(HELD_OUT_FRAMES)
    frames = np.stack([val.images[t] for t in HELD_OUT_FRAMES])
    qpos = np.stack([val.qpos[t] for t in HELD_OUT_FRAMES]).astype(np.float32)
    noise = make_tensor("checkpoint_parity.noise", (k, cfg.chunk, cfg.action_dim), "data")
    # The standard normal the policy starts from, from the deterministic uniform stream.
    noise = np.clip(noise, -0.999999, 0.999999)
    noise = (np.sqrt(2.0) * torch.erfinv(torch.from_numpy(noise.astype(np.float64)))).numpy()
    noise = noise.astype(np.float32)
    acts = []
    with torch.no_grad():
        for i in range(k):
            cams = [frames[i, c] for c in range(cfg.n_cameras)]
            x = torch.from_numpy(noise[i])[None]
            acts.append(policy.act(cams, qpos[i], x, make_scheduler(cfg))[0].numpy())
    np.save(os.path.join(par, "frames.npy"), frames)
    np.save(os.path.join(par, "qpos.npy"), qpos)
    np.save(os.path.join(par, "noise.npy"), noise)
    np.save(os.path.join(par, "actions.npy"), np.stack(acts).astype(np.float32))
    for i in range(k):
        np.save(os.path.join(cal, f"held_{i}.npy"), frames[i])
    # Training frames for the int8 calibration: spread over the training episodes and time.
    names = ds["train_episodes"]
    rng = np.random.default_rng(0)
    for j in range(TRAIN_FRAMES):
        ep = episode(names[(j * len(names)) // TRAIN_FRAMES])
        t = int(rng.integers(0, ep.frames))
        np.save(os.path.join(cal, f"train_{j}.npy"), ep.images[t])
    with open(os.path.join(par, "manifest.json"), "w") as f:
        json.dump({"episode": val.name, "frames": list(HELD_OUT_FRAMES),
                   "checkpoint": os.path.basename(a.checkpoint),
                   "what": "python/midmoe_ref Policy.act (f32 experts) on held-out frames",
                   "versions": checkpoint.versions()}, f, indent=1)
    print(f"parity goldens of {k} held-out frames of {val.name} and {TRAIN_FRAMES} "
          f"calibration frames written beside {a.checkpoint}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
