"""The reference's parts that need only numpy: the deterministic-init formula (the Rust side
regenerates the same weights from it) and the config's TOML. CI runs these (scripts/test.sh);
the model's checks, which need torch, are test_ref.py (scripts/test-torch.sh).
"""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from midmoe_ref import config as C
from midmoe_ref.init import (_uniform_numpy, first_values, fnv1a64, splitmix64_values,
                             uniform_python)

PYTHON = Path(__file__).resolve().parents[1]

# make_tensor("conv1.weight", [4,3,7,7], "weight")[:4] as f32 bit patterns (the Rust side
# checks the same numbers).
CONV1_FIRST4_BITS = [0x3BF3A505, 0x3D25A5AC, 0xBDA12C28, 0x3D1F972E]


# ---- init formula --------------------------------------------------------------------------
def test_hash_and_stream_known_vectors():
    assert fnv1a64("") == 0xCBF29CE484222325
    assert fnv1a64("a") == 0xAF63DC4C8601EC8C
    # SplitMix64 reference outputs for seed 0 (Vigna's splitmix64.c)
    assert splitmix64_values(0, 3) == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]


def test_conv1_first_values():
    vals = first_values("conv1.weight", [4, 3, 7, 7], "weight")
    print("\nconv1.weight [4,3,7,7] first 4:", [f"{v:.9g}" for v in vals],
          "fnv1a64 = 0x%016x" % fnv1a64("conv1.weight"))
    bits = np.array(vals, dtype=np.float32).view(np.uint32).tolist()
    assert bits == CONV1_FIRST4_BITS
    # the formula spelled out once more, independently
    seed = fnv1a64("conv1.weight")
    u = (splitmix64_values(seed, 1)[0] >> 11) * 2.0 ** -53
    assert np.float32((2 * u - 1) / math.sqrt(147)) == np.float32(vals[0])


def test_numpy_path_is_bit_identical():
    for name in ("conv1.weight", "layer4.1.conv2.weight", "decoder.action_pos_embed", "x"):
        for n in (1, 7, 5000):
            assert np.array_equal(uniform_python(name, n), _uniform_numpy(name, n))


# ---- config ---------------------------------------------------------------------------------
def test_toml_roundtrip(tmp_path):
    cfg = C.tiny()
    path = tmp_path / "c.toml"
    path.write_text(C.to_toml(cfg))
    assert C.load_toml(str(path)) == cfg


def test_the_config_and_the_formula_import_without_torch():
    # What lets CI run this file without torch: the package, its config and its init formula
    # do not pull torch in (a fresh interpreter, whatever this one has imported).
    code = ("import sys, midmoe_ref, midmoe_ref.config, midmoe_ref.init; "
            "print('torch' in sys.modules, midmoe_ref.tiny().n_cameras)")
    out = subprocess.run([sys.executable, "-c", code], cwd=PYTHON, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", str(C.tiny().n_cameras)]
