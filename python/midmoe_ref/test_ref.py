"""Self-checks of the PyTorch reference, from the repo root:
    scripts/test-torch.sh        (or: PYTHONPATH=python python -m pytest -p no:cacheprovider python/midmoe_ref -s -q)
(-s shows the init formula's first values for the Rust side)

Needs torch/torchvision/diffusers/safetensors (python/requirements.txt). The parts that need
only numpy (the init formula, the config) are test_ref_numpy.py, which CI runs.
"""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
import torchvision

from midmoe_ref import config as C
from midmoe_ref.export import (expert_checkpoint, normalise_expert_names,
                               torchvision_trunk_state_dict)
from midmoe_ref.init import (deterministic_state_dict, init_module, kind_from_name, make_tensor,
                             module_kinds)
from midmoe_ref.model import Policy, ResNetTrunk, decode_head, make_scheduler
from midmoe_ref.preprocess import preprocess

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
GOLDEN = os.path.join(ROOT, "models", "tests", "golden")


def tiny_policy(fusion="moe"):
    cfg = C.tiny()
    cfg.fusion = fusion
    p = Policy(cfg).eval()
    init_module(p)
    return p


def frames_and_inputs(cfg):
    frames = [make_tensor(f"input.camera.{i}", [48, 64, 3], "data_uint8") for i in range(cfg.n_cameras)]
    qpos = make_tensor("input.qpos", [14], "data")
    noisy = torch.from_numpy(make_tensor("input.noisy_actions", [10, 14], "data"))[None]
    return frames, qpos, noisy


# ---- init rules (the formula itself: test_ref_numpy.py) ---------------------------------
def test_init_is_reproducible_and_rules_hold():
    a, b = tiny_policy(), tiny_policy()
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(va, vb), k
    sd = a.state_dict()
    assert sd["cameras.0.trunk.bn1.num_batches_tracked"].dtype == torch.int64
    assert int(sd["cameras.0.trunk.bn1.num_batches_tracked"]) == 0
    rv = sd["cameras.0.trunk.bn1.running_var"]
    assert (rv >= 0.5).all() and (rv < 1.5).all()
    ln = sd["encoder.norm.weight"]
    assert (ln >= 0.9).all() and (ln <= 1.1).all()
    assert sd["token_pos_embed"].abs().max() <= 0.02
    w = sd["decoder.action_in.weight"]   # [32, 14] -> |s| / sqrt(14)
    assert w.abs().max() <= 1 / math.sqrt(14)


@pytest.mark.parametrize("fusion", C.FUSIONS)
def test_name_rule_matches_module_types(fusion):
    p = tiny_policy(fusion)
    kinds = module_kinds(p)
    for k, v in p.state_dict().items():
        assert kind_from_name(k, v.shape) == kinds[k], k


# ---- structure ----------------------------------------------------------------------------
@pytest.mark.parametrize("ctor,block,layers", [
    (torchvision.models.resnet18, "basic", [2, 2, 2, 2]),
    (torchvision.models.resnet34, "basic", [3, 4, 6, 3]),
    (torchvision.models.resnet50, "bottleneck", [3, 4, 6, 3])])
def test_trunk_names_equal_torchvision(ctor, block, layers):
    ours = ResNetTrunk(C.TrunkConfig(block, layers, 64)).state_dict()
    tv = torchvision_trunk_state_dict(ctor())
    assert list(ours) == list(tv)
    assert all(ours[k].shape == tv[k].shape for k in ours)


def test_trunk_forward_equals_torchvision_resnet18():
    tv = torchvision.models.resnet18().eval()
    init_module(tv)
    trunk = ResNetTrunk(C.TrunkConfig("basic", [2, 2, 2, 2], 64)).eval()
    trunk.load_state_dict(torchvision_trunk_state_dict(tv), strict=True)
    x = torch.from_numpy(make_tensor("input", [1, 3, 64, 64], "data"))
    tv.fc = torch.nn.Identity()
    with torch.no_grad():
        assert torch.allclose(trunk(x).mean(dim=(2, 3)), tv(x), rtol=0, atol=1e-6)


def test_tiny_state_dict_names():
    p = tiny_policy()
    sd = p.state_dict()
    for name, shape in [("cameras.3.trunk.layer4.0.downsample.0.weight", [32, 16, 1, 1]),
                        ("cameras.0.input_proj.weight", [32, 32]),
                        ("token_pos_embed", [4, 32]), ("camera_embed", [4, 32]),
                        ("expert_type_embed", [2, 32]), ("proprio.fc1.weight", [32, 14]),
                        ("experts.0.head.weight", [4, 32]), ("experts.1.head.weight", [20, 32]),
                        ("experts.1.embed.bias", [32]),
                        ("encoder.layers.1.self_attn.q_proj.weight", [32, 32]),
                        ("encoder.layers.0.ffn.fc1.weight", [64, 32]), ("encoder.norm.bias", [32]),
                        ("fusion.cross_attn.out_proj.bias", [32]), ("fusion.norm2.weight", [32]),
                        ("decoder.time_mlp.fc2.weight", [32, 32]),
                        ("decoder.action_pos_embed", [10, 32]),
                        ("decoder.layers.1.cross_attn.k_proj.weight", [32, 32]),
                        ("decoder.layers.0.norm3.weight", [32]),
                        ("decoder.action_out.weight", [14, 32])]:
        assert list(sd[name].shape) == shape, name
    for fusion in ("concat", "early"):
        assert not any(k.startswith("fusion.") for k in tiny_policy(fusion).state_dict())


@pytest.mark.parametrize("fusion,n_mem,n_m", [("moe", 17, 19), ("concat", 17, 19), ("early", 19, 19)])
def test_fusion_variants_run(fusion, n_mem, n_m):
    p = tiny_policy(fusion)
    frames, qpos, noisy = frames_and_inputs(p.cfg)
    with torch.no_grad():
        o = p.encode_frames(frames, qpos)
        assert [tuple(x.shape) for x in o["cam_pre"]] == [(3, 64, 64)] * 4
        assert [tuple(x.shape) for x in o["cam_feature"]] == [(1, 32, 2, 2)] * 4
        assert tuple(o["expert"][0]["head"].shape) == (1, 4)
        assert tuple(o["expert"][1]["decoded"].shape) == (1, 10, 2)
        assert tuple(o["memory"].shape) == (1, n_mem, 32)
        assert tuple(o["M"].shape) == (1, n_m, 32)
        eps = p.denoise(o["M"], noisy, 37)
        assert tuple(eps.shape) == (1, 10, 14) and torch.isfinite(eps).all()
        final = p.sample(o["M"], noisy, make_scheduler(p.cfg))
        assert tuple(final.shape) == (1, 10, 14) and torch.isfinite(final).all()


def test_decode_heads():
    for kind, dim in C.OUT_DIM.items():
        raw = torch.from_numpy(make_tensor("raw." + kind, [1, dim], "data")) * 3
        out = decode_head(kind, raw)
        assert out.numel() == dim, kind
    q = decode_head("grasp", torch.ones(1, 10) * 2)[0, 6:]
    assert torch.allclose(q.norm(), torch.tensor(1.0))


def test_ddim_schedule():
    s = make_scheduler(C.tiny())
    assert [int(t) for t in s.timesteps] == [40, 30, 20, 10, 0]
    assert s.alphas_cumprod.dtype == torch.float32


# ---- preprocessing ----------------------------------------------------------------------
def _bilinear_np(x, oh, ow):
    """Half-pixel bilinear (align_corners=False, no antialias), PyTorch's clamping."""
    c, ih, iw = x.shape

    def axis(o, i):
        src = np.maximum((np.arange(o) + 0.5) * (i / o) - 0.5, 0.0)
        i0 = np.floor(src).astype(int)
        i0 = np.minimum(i0, i - 1)
        i1 = np.minimum(i0 + 1, i - 1)
        return i0, i1, src - i0

    y0, y1, ly = axis(oh, ih)
    x0, x1, lx = axis(ow, iw)
    top = x[:, y0][:, :, x0] * (1 - lx) + x[:, y0][:, :, x1] * lx
    bot = x[:, y1][:, :, x0] * (1 - lx) + x[:, y1][:, :, x1] * lx
    return top * (1 - ly[:, None]) + bot * ly[:, None]


@pytest.mark.parametrize("hw", [(48, 64), (100, 80), (64, 64), (31, 97)])
def test_preprocess_is_half_pixel_bilinear(hw):
    frame = make_tensor(f"pre.{hw}", [*hw, 3], "data_uint8")
    got = preprocess(frame, 64, 64).numpy()
    x = frame.astype(np.float64).transpose(2, 0, 1) / 255.0
    ref = _bilinear_np(x, 64, 64)
    mean = np.array([0.485, 0.456, 0.406])[:, None, None]
    std = np.array([0.229, 0.224, 0.225])[:, None, None]
    assert np.abs(got - (ref - mean) / std).max() < 1e-5


# ---- export -----------------------------------------------------------------------------
def test_expert_checkpoint_names():
    p = tiny_policy()
    ck = expert_checkpoint(p, 1)
    assert "trunk.conv1.weight" in ck and "head.weight" in ck and "embed.bias" in ck
    tv = torchvision_trunk_state_dict(torchvision.models.resnet18())
    names = normalise_expert_names(tv)
    assert all(k.startswith("trunk.") for k in names)


# ---- the committed goldens agree with this code -----------------------------------------
def test_committed_tiny_goldens():
    from safetensors.torch import load_file

    g = lambda n: np.load(os.path.join(GOLDEN, "tiny", n + ".npy"))  # noqa: E731
    p = tiny_policy()
    st = load_file(os.path.join(GOLDEN, "tiny", "weights.safetensors"))
    det = deterministic_state_dict(p)
    assert set(st) == set(det) and all(np.array_equal(st[k].numpy(), det[k]) for k in det)
    frames = [g(f"input_camera{i}") for i in range(4)]
    with torch.no_grad():
        o = p.encode_frames(frames, g("input_qpos"))
        eps = p.denoise(o["M"], torch.from_numpy(g("input_noisy_actions"))[None],
                        int(g("input_timestep")[0]))
        final = p.sample(o["M"], torch.from_numpy(g("input_noisy_actions"))[None],
                         make_scheduler(p.cfg))
    close = lambda a, n: np.testing.assert_allclose(a.numpy().reshape(g(n).shape), g(n), rtol=1e-5, atol=1e-5)  # noqa: E731
    close(o["cam_pre"][2], "cam2_preprocessed")
    close(o["M"][0], "M")
    close(eps[0], "decoder_out")
    close(final[0], "ddim_final_actions")


def test_committed_resnet18_goldens():
    tv = torchvision.models.resnet18().eval()
    init_module(tv)
    tv.fc = torch.nn.Identity()
    x = np.load(os.path.join(GOLDEN, "resnet18", "input.npy"))
    assert np.array_equal(x, make_tensor("input", [1, 3, 64, 64], "data"))
    with torch.no_grad():
        f = tv(torch.from_numpy(x))[0].numpy()
    np.testing.assert_allclose(f, np.load(os.path.join(GOLDEN, "resnet18", "features.npy")),
                               rtol=1e-5, atol=1e-6)
