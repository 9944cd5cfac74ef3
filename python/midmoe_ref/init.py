"""Deterministic test weights (models/ARCHITECTURE.md, "Deterministic test weights").

Every value is a pure function of the tensor's name, so the Rust side regenerates the same
weights without any file:

    seed  = FNV-1a 64-bit of the UTF-8 name (offset 0xcbf29ce484222325, prime 0x100000001b3)
    state = seed; for each element (row-major):
        state = (state + 0x9E3779B97F4A7C15) mod 2^64        # the SplitMix64 state is the
        z = state                                              # incremented value; the mix
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) mod 2^64   # works on a copy (standard
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) mod 2^64   # SplitMix64, Vigna 2015)
        next = z ^ (z >> 31)
        u = (next >> 11) * 2^-53          (f64, exact)
        s = 2*u - 1                        (f64)
    value, all in f64, then rounded once to f32 (round-to-nearest-even):
        conv/linear weight      s / sqrt(fan_in)      (fan_in = prod(shape[1:]); IEEE sqrt)
        conv/linear bias        0.1 * s
        BatchNorm weight        0.5 + u
        BatchNorm bias          0.1 * s
        BatchNorm running_mean  0.1 * s
        BatchNorm running_var   0.5 + u
        num_batches_tracked     0 (int64, no stream used)
        embeddings (*_embed)    0.02 * s
        LayerNorm weight        1 + 0.1 * s
        LayerNorm bias          0.1 * s
        normalisation offset    0  (normalization.{qpos,action}.offset: the identity
        normalisation scale     1   transform, so untrained weights keep raw units)
        plain data ("input")    s

The reference implementation uses Python ints masked to 64 bits (`splitmix64_values`); a
numpy uint64 path (`_uniform_numpy`) gives identical bits and is used for large tensors; the
tests check the two agree.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np

MASK64 = (1 << 64) - 1
FNV_OFFSET = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3
GOLDEN_GAMMA = 0x9E3779B97F4A7C15
MIX1 = 0xBF58476D1CE4E5B9
MIX2 = 0x94D049BB133111EB
TWO_POW_M53 = 2.0 ** -53

# Tensors at or above this element count use the (bit-identical) numpy path.
NUMPY_THRESHOLD = 4096


def fnv1a64(name: str) -> int:
    h = FNV_OFFSET
    for b in name.encode("utf-8"):
        h ^= b
        h = (h * FNV_PRIME) & MASK64
    return h


def splitmix64_next(state: int) -> tuple[int, int]:
    """One step: returns (new_state, output)."""
    state = (state + GOLDEN_GAMMA) & MASK64
    z = state
    z = ((z ^ (z >> 30)) * MIX1) & MASK64
    z = ((z ^ (z >> 27)) * MIX2) & MASK64
    return state, z ^ (z >> 31)


def splitmix64_values(seed: int, n: int) -> list[int]:
    """The first n outputs of a SplitMix64 stream seeded with `seed` (pure Python ints)."""
    out = []
    state = seed & MASK64
    for _ in range(n):
        state, v = splitmix64_next(state)
        out.append(v)
    return out


def uniform_python(name: str, n: int) -> np.ndarray:
    """u in [0,1) as f64, the reference (Python int) implementation."""
    return np.array([(v >> 11) * TWO_POW_M53 for v in splitmix64_values(fnv1a64(name), n)],
                    dtype=np.float64)


def _uniform_numpy(name: str, n: int) -> np.ndarray:
    """Same bits as uniform_python, vectorised with wrapping uint64 arithmetic."""
    seed = np.uint64(fnv1a64(name))
    with np.errstate(over="ignore"):
        k = np.arange(1, n + 1, dtype=np.uint64)
        z = seed + k * np.uint64(GOLDEN_GAMMA)        # state after k increments
        z = (z ^ (z >> np.uint64(30))) * np.uint64(MIX1)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(MIX2)
        z = z ^ (z >> np.uint64(31))
    # (next >> 11) < 2^53 is exact in f64; * 2^-53 is exact.
    return (z >> np.uint64(11)).astype(np.float64) * TWO_POW_M53


def uniform(name: str, n: int) -> np.ndarray:
    if n >= NUMPY_THRESHOLD:
        return _uniform_numpy(name, n)
    return uniform_python(name, n)


# Parameter kinds understood by `make_tensor`.
KINDS = ("weight", "bias", "bn_weight", "bn_bias", "running_mean", "running_var",
         "num_batches_tracked", "embed", "ln_weight", "ln_bias", "norm_offset", "norm_scale",
         "data", "data_uint8")


def make_tensor_f64(name: str, shape: Sequence[int], kind: str) -> np.ndarray:
    """The f64 values (before the f32 cast) for a tensor of this name, shape and kind."""
    shape = tuple(int(d) for d in shape)
    n = int(np.prod(shape, dtype=np.int64)) if shape else 1
    u = uniform(name, n)
    s = 2.0 * u - 1.0
    if kind == "weight":
        fan_in = int(np.prod(shape[1:], dtype=np.int64)) if len(shape) > 1 else 1
        v = s / math.sqrt(fan_in)
    elif kind in ("bias", "bn_bias", "running_mean", "ln_bias"):
        v = 0.1 * s
    elif kind in ("bn_weight", "running_var"):
        v = 0.5 + u
    elif kind == "embed":
        v = 0.02 * s
    elif kind == "ln_weight":
        v = 1.0 + 0.1 * s
    elif kind == "data":
        v = s
    else:
        raise ValueError(f"kind {kind!r} has no f64 values")
    return v.reshape(shape)


def make_tensor(name: str, shape: Sequence[int], kind: str) -> np.ndarray:
    """The deterministic tensor: f32 (int64 for num_batches_tracked, uint8 for data_uint8)."""
    shape = tuple(int(d) for d in shape)
    if kind == "num_batches_tracked":
        return np.zeros(shape, dtype=np.int64)
    if kind in ("norm_offset", "norm_scale"):
        return np.full(shape, 0.0 if kind == "norm_offset" else 1.0, dtype=np.float32)
    if kind == "data_uint8":
        # uint8 test images: floor(u * 256), u in [0,1) -> 0..255.
        n = int(np.prod(shape, dtype=np.int64))
        return np.floor(uniform(name, n) * 256.0).astype(np.uint8).reshape(shape)
    return make_tensor_f64(name, shape, kind).astype(np.float32)


def kind_from_name(name: str, shape: Sequence[int]) -> str:
    """The kind of a policy / torchvision state-dict entry from its name and rank alone.

    This is the rule a name-only implementation (the Rust side) can use; `init_module`
    classifies by module type and the tests assert both agree on every entry.
      * ends with `num_batches_tracked` / `running_mean` / `running_var` -> those kinds
      * last component ends with `_embed` (a bare parameter) -> embed
      * `*.weight` of rank >= 2 -> weight (conv / linear); `*.bias` whose module has a
        rank>=2 weight -> bias
      * rank-1 `weight`/`bias` of a module named `bn*` or `downsample.1` -> BatchNorm
      * rank-1 `weight`/`bias` of a module named `norm*` -> LayerNorm
      * `normalization.*.offset` / `.scale` -> norm_offset / norm_scale
    """
    parts = name.split(".")
    last = parts[-1]
    module = parts[-2] if len(parts) >= 2 else ""
    if parts[0] == "normalization" and last in ("offset", "scale"):
        return "norm_" + last
    if last in ("num_batches_tracked", "running_mean", "running_var"):
        return last
    if last.endswith("_embed"):
        return "embed"
    if last == "weight" and len(shape) >= 2:
        return "weight"
    is_bn = module.startswith("bn") or (module == "1" and len(parts) >= 3 and parts[-3] == "downsample")
    is_ln = module.startswith("norm")
    if last in ("weight", "bias"):
        if is_bn:
            return "bn_" + last
        if is_ln:
            return "ln_" + last
        if last == "bias":
            return "bias"
    raise ValueError(f"cannot classify {name!r} with shape {tuple(shape)}")


def module_kinds(module) -> dict[str, str]:
    """kind of every state-dict entry of a torch module, from the module types."""
    import torch.nn as nn

    kinds: dict[str, str] = {}
    for mname, m in module.named_modules():
        prefix = mname + "." if mname else ""
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            kinds[prefix + "weight"] = "weight"
            if m.bias is not None:
                kinds[prefix + "bias"] = "bias"
        elif isinstance(m, nn.BatchNorm2d):
            kinds[prefix + "weight"] = "bn_weight"
            kinds[prefix + "bias"] = "bn_bias"
            kinds[prefix + "running_mean"] = "running_mean"
            kinds[prefix + "running_var"] = "running_var"
            kinds[prefix + "num_batches_tracked"] = "num_batches_tracked"
        elif isinstance(m, nn.LayerNorm):
            kinds[prefix + "weight"] = "ln_weight"
            kinds[prefix + "bias"] = "ln_bias"
        for pname, _ in m.named_parameters(recurse=False):
            if pname.endswith("_embed"):
                kinds[prefix + pname] = "embed"
        if type(m).__name__ == "Affine":
            kinds[prefix + "offset"] = "norm_offset"
            kinds[prefix + "scale"] = "norm_scale"
    return kinds


def deterministic_state_dict(module) -> dict[str, "np.ndarray"]:
    """The deterministic values of every entry of module.state_dict()."""
    kinds = module_kinds(module)
    out = {}
    for name, t in module.state_dict().items():
        if name not in kinds:
            raise ValueError(f"no init rule for state-dict entry {name!r}")
        out[name] = make_tensor(name, t.shape, kinds[name])
    return out


def init_module(module) -> None:
    """Overwrite every parameter and buffer of `module` with the deterministic values."""
    import torch

    sd = {k: torch.from_numpy(v) for k, v in deterministic_state_dict(module).items()}
    module.load_state_dict(sd, strict=True)


def first_values(name: str, shape: Iterable[int], kind: str, k: int = 4) -> list[float]:
    return [float(x) for x in make_tensor(name, tuple(shape), kind).reshape(-1)[:k]]
