"""The deployable artefact: one safetensors file with the policy's weights (the contract's
names, python/midmoe_ref), its normalisation statistics (`normalization.*`), and metadata:

    format            "pt"
    midmoe.config     the model config's TOML text, as the Rust side reads it
    midmoe.trained    JSON: what it is and what it was trained on (stage, variant, policy_trained,
                      dataset, episodes, frames, steps, seed, losses, versions)

midmoe refuses a checkpoint whose `midmoe.config` differs from the config it is asked to
run, and treats one whose `policy_trained` is false (a stage-1 export: trained experts in an
untrained policy) as untrained weights.
"""
from __future__ import annotations

import json
import os
import subprocess

import torch
from safetensors import safe_open
from safetensors.torch import save_file

CONFIG_KEY = "midmoe.config"
TRAINED_KEY = "midmoe.trained"


def git_commit() -> str:
    try:
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        return subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def versions() -> dict:
    import numpy
    import safetensors
    import torchvision
    import diffusers
    return {"torch": torch.__version__, "torchvision": torchvision.__version__,
            "diffusers": diffusers.__version__, "safetensors": safetensors.__version__,
            "numpy": numpy.__version__, "commit": git_commit()}


def export(state_dict: dict, path: str, config_toml: str, trained: dict) -> None:
    """Writes `path` whole (`.partial`, then renamed)."""
    tensors = {k: v.detach().to(torch.float32 if v.dtype.is_floating_point else v.dtype)
               .contiguous().clone() for k, v in state_dict.items()}
    meta = {"format": "pt", CONFIG_KEY: config_toml,
            TRAINED_KEY: json.dumps({**trained, "versions": versions()}, sort_keys=True)}
    tmp = path + ".partial"
    save_file(tensors, tmp, metadata=meta)
    os.replace(tmp, path)


def read_metadata(path: str) -> dict:
    with safe_open(path, framework="pt") as f:
        return dict(f.metadata() or {})


def load_tensors(path: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file
    return load_file(path)
