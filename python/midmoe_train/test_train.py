"""The trainer on a tiny synthetic dataset (seconds, CPU): scripts/test-torch.sh, or

    MIDMOE_BIN=target/debug/midmoe PYTHONPATH=python target/torch-venv/bin/python -m pytest -q python/midmoe_train

Needs torch, torchvision, diffusers, safetensors, h5py, tqdm, matplotlib (python/requirements.txt),
and for the smoke test's Rust half the `midmoe` binary, named by MIDMOE_BIN.
"""
from __future__ import annotations

import json
import os
import subprocess
import types

import numpy as np
import pytest
import torch

from midmoe_ref import config as C
from midmoe_ref.model import Policy, make_scheduler

from midmoe_train import checkpoint, data, loop, stage1, stage2

H, W, T = 64, 64, 24

TOML = """
name = "test"
fusion = "moe"
[cameras]
count = 4
height = 64
width = 64
[trunk]
block = "basic"
layers = [1, 1, 1, 1]
base_width = 4
[[experts]]
kind = "bbox2d"
camera = 0
height = 64
width = 64
trunk = { block = "basic", layers = [1, 1, 1, 1], base_width = 4 }
[[experts]]
kind = "trace2d"
camera = 0
height = 64
width = 64
trunk = { block = "basic", layers = [1, 1, 1, 1], base_width = 4 }
[transformer]
d_model = 32
heads = 4
ffn = 64
encoder_layers = 1
decoder_layers = 1
[action]
dim = 14
chunk = 4
[diffusion]
inference_steps = 5
[diffusion.scheduler]
num_train_timesteps = 20
beta_schedule = "squaredcos_cap_v2"
prediction_type = "epsilon"
clip_sample = true
"""


def write_episode(path: str, seed: int, size=(H, W)) -> None:
    """A cube (a bright square) that moves; the arm's joints follow it."""
    import h5py

    rng = np.random.default_rng(seed)
    imgs = np.zeros((T, *size, 3), dtype=np.uint8)
    boxes = np.zeros((T, 4))
    qpos = np.zeros((T, 14))
    for t in range(T):
        x, y = 10 + t + seed % 5, 20 + (seed % 7)
        imgs[t, y:y + 8, x:x + 8] = (200, 60, 40)
        boxes[t] = (x - 0.5, y - 0.5, x + 7.5, y + 7.5)
        qpos[t, 7:13] = 0.01 * t + 0.1 * np.sin(seed + np.arange(6))
        qpos[t, 13] = 0.5 + 0.4 * np.sin(t / 5 + seed)
    action = np.roll(qpos, -1, axis=0)
    action[-1] = qpos[-1]
    with h5py.File(path, "w") as f:
        f["observations/qpos"] = qpos
        f["action"] = action
        for cam in data.CAMERAS:
            f[f"observations/images/{cam}"] = imgs + rng.integers(0, 8, imgs.shape, dtype=np.uint8)
        f["world/boxes/cam_high"] = boxes
        f["world/contacts"] = np.zeros((T, 2), dtype=np.uint8)
        f.attrs["task"] = "test"


def write_labels(labels: str, name: str) -> None:
    d = os.path.join(labels, name)
    os.makedirs(d, exist_ok=True)
    tr = np.tile(np.linspace(0.2, 0.8, 10)[None, :, None], (T, 1, 2)).astype(np.float32)
    for arm in data.ARMS:
        np.save(os.path.join(d, f"cam_high_{arm}_trace2d.npy"), tr)
    json.dump({"frames": T, "horizon": {"points": 10, "stride": 10}}, open(os.path.join(d, "labels.json"), "w"))


@pytest.fixture()
def dataset(tmp_path):
    demos, labels = tmp_path / "demos", tmp_path / "labels"
    demos.mkdir()
    for i in range(3):
        write_episode(str(demos / f"episode_{i}.hdf5"), i)
        write_labels(str(labels), f"episode_{i}")
    cfg_path = tmp_path / "test.toml"
    cfg_path.write_text(TOML)
    return types.SimpleNamespace(demos=str(demos), labels=str(labels), cfg=str(cfg_path),
                                 root=tmp_path)


def args(ds, out, **kw):
    base = dict(config=ds.cfg, dataset=ds.demos, out=str(out), steps=40, batch=16, lr=2e-3,
                seed=0, threads=1, val_fraction=0.34, eval_every=20, checkpoint_every=10,
                time_budget_min=None, labels=ds.labels, experts=None, weights=None,
                unweighted=True, no_experts=False, state_only=False)
    base.update(kw)
    return types.SimpleNamespace(**base)


def cfg_of(path):
    text = open(path).read()
    return C.from_dict(__import__("tomllib").loads(text)), text


def losses(out):
    return [r["loss"] for r in loop.read_log(os.path.join(out, "log.jsonl"))]


def test_stage1_reduces_the_loss_and_exports_the_experts(dataset):
    cfg, text = cfg_of(dataset.cfg)
    out = dataset.root / "s1"
    r = stage1.run(args(dataset, out), cfg, text)
    ls = losses(out)
    assert len(ls) == 40
    assert np.mean(ls[-5:]) < 0.5 * np.mean(ls[:5]), ls
    meta = checkpoint.read_metadata(r["checkpoint"])
    assert json.loads(meta[checkpoint.TRAINED_KEY])["policy_trained"] is False
    assert meta[checkpoint.CONFIG_KEY] == text
    assert os.path.getsize(os.path.join(out, "loss.png")) > 1000


def test_stage2_learns_exports_statistics_and_reloads_identically(dataset):
    cfg, text = cfg_of(dataset.cfg)
    s1 = stage1.run(args(dataset, dataset.root / "s1", steps=10), cfg, text)
    cfg, text = cfg_of(dataset.cfg)
    out = dataset.root / "s2"
    r = stage2.run(args(dataset, out, experts=s1["checkpoint"], steps=60), cfg, text)
    ls = losses(out)
    assert np.mean(ls[-10:]) < np.mean(ls[:10]), ls
    sd = checkpoint.load_tensors(r["checkpoint"])
    # The statistics of the training episodes, not the identity.
    assert not torch.allclose(sd["normalization.action.scale"], torch.ones(14))
    p = Policy(cfg)
    p.load_state_dict(sd, strict=True)
    p.eval()
    # The experts are stage 1's, frozen.
    s1sd = checkpoint.load_tensors(s1["checkpoint"])
    assert torch.equal(sd["experts.0.trunk.conv1.weight"], s1sd["experts.0.trunk.conv1.weight"])
    # Export -> load -> the same actions as the module that was exported.
    frames = [np.full((H, W, 3), 90, np.uint8)] * 4
    qpos = np.linspace(-0.2, 0.2, 14)
    noise = torch.randn(1, cfg.chunk, 14, generator=torch.Generator().manual_seed(1))
    q = Policy(cfg)
    q.load_state_dict(checkpoint.load_tensors(r["checkpoint"]), strict=True)
    q.eval()
    with torch.no_grad():
        a = p.act(frames, qpos, noise, make_scheduler(cfg))
        b = q.act(frames, qpos, noise, make_scheduler(cfg))
    assert torch.equal(a, b)
    # De-normalised: inside the training range (x0 is clipped to [-1, 1]).
    lo = sd["normalization.action.offset"] - sd["normalization.action.scale"]
    hi = sd["normalization.action.offset"] + sd["normalization.action.scale"]
    assert bool(((a >= lo - 1e-5) & (a <= hi + 1e-5)).all())


def test_a_resumed_run_continues_from_its_last_step_to_the_same_weights(dataset):
    cfg, text = cfg_of(dataset.cfg)
    whole = dataset.root / "whole"
    stage2.run(args(dataset, whole, no_experts=True, steps=12), cfg, text)
    cfg, text = cfg_of(dataset.cfg)
    parts = dataset.root / "parts"
    # time budget 0: stops (and saves) after its first step.
    first = stage2.run(args(dataset, parts, no_experts=True, steps=12, time_budget_min=0.0), cfg, text)
    assert first["step"] == 1 and not first["finished"]
    cfg, text = cfg_of(dataset.cfg)
    second = stage2.run(args(dataset, parts, no_experts=True, steps=12), cfg, text)
    assert second["step"] == 12 and second["finished"]
    steps = [r["step"] for r in loop.read_log(os.path.join(parts, "log.jsonl"))]
    assert steps == list(range(1, 13))
    a = checkpoint.load_tensors(os.path.join(whole, "policy.safetensors"))
    b = checkpoint.load_tensors(os.path.join(parts, "policy.safetensors"))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # The baseline has no expert tensors, and says which config it is.
    assert not any(k.startswith(("experts.", "fusion.", "expert_type_embed")) for k in a)
    meta = checkpoint.read_metadata(os.path.join(whole, "policy.safetensors"))
    assert "[[experts]]" not in meta[checkpoint.CONFIG_KEY]


def test_bad_inputs_are_named(dataset, tmp_path):
    cfg, text = cfg_of(dataset.cfg)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(data.DataError, match="no episode files"):
        stage1.run(args(dataset, tmp_path / "o1", dataset=str(empty)), cfg, text)
    # An episode without labels.
    write_episode(os.path.join(dataset.demos, "episode_9.hdf5"), 9)
    with pytest.raises(data.DataError, match="episode_9: no labels"):
        stage1.run(args(dataset, tmp_path / "o2"), cfg, text)
    os.remove(os.path.join(dataset.demos, "episode_9.hdf5"))
    # Frames of another size than the config's.
    write_episode(os.path.join(dataset.demos, "episode_8.hdf5"), 8, size=(32, 48))
    write_labels(dataset.labels, "episode_8")
    with pytest.raises(data.DataError, match=r"--camera-size 64x64"):
        stage1.run(args(dataset, tmp_path / "o3"), cfg, text)
    os.remove(os.path.join(dataset.demos, "episode_8.hdf5"))
    # Stage 2 without the experts it needs.
    with pytest.raises(data.DataError, match="--experts"):
        stage2.run(args(dataset, tmp_path / "o4"), cfg, text)
    # A weighted run without weights.
    with pytest.raises(data.DataError, match="--weights"):
        stage2.run(args(dataset, tmp_path / "o5", unweighted=False), cfg, text)


def midmoe_bin() -> str:
    path = os.environ.get("MIDMOE_BIN")
    assert path, "MIDMOE_BIN must name the midmoe binary (scripts/test-torch.sh builds and sets it)"
    assert os.access(path, os.X_OK), f"MIDMOE_BIN={path} is not an executable"
    return path


def test_smoke_a_short_training_run_learns_and_its_export_runs_in_midmoe_as_in_pytorch(dataset):
    """A few steps of both stages on the tiny dataset: the loss falls, and `midmoe forward`
    gives, from the exported checkpoint alone (its config is in it), PyTorch's actions."""
    cfg, text = cfg_of(dataset.cfg)
    s1 = stage1.run(args(dataset, dataset.root / "s1", steps=10), cfg, text)
    cfg, text = cfg_of(dataset.cfg)
    out = dataset.root / "s2"
    r = stage2.run(args(dataset, out, experts=s1["checkpoint"], steps=30), cfg, text)
    ls = losses(out)
    assert len(ls) == 30 and np.mean(ls[-5:]) < np.mean(ls[:5]), ls

    p = Policy(cfg)
    p.load_state_dict(checkpoint.load_tensors(r["checkpoint"]), strict=True)
    p.eval()
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(cfg.n_cameras)]
    qpos = np.linspace(-0.2, 0.2, 14, dtype=np.float32)
    noise = torch.randn(1, cfg.chunk, 14, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = p.act(frames, qpos, noise, make_scheduler(cfg))[0].numpy()

    io = dataset.root / "io"
    io.mkdir()
    inputs = []
    for i, f in enumerate(frames):
        np.save(io / f"camera{i}.npy", f)
        inputs.append(io / f"camera{i}.npy")
    np.save(io / "qpos.npy", qpos)
    np.save(io / "noise.npy", noise[0].numpy())
    inputs += [io / "qpos.npy", io / "noise.npy"]
    cmd = [midmoe_bin(), "forward", "--weights", r["checkpoint"], "--module", "policy"]
    for path in inputs:
        cmd += ["--input", str(path)]
    cmd += ["--output", str(io / "actions.npy")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    got = np.load(io / "actions.npy")
    assert got.shape == want.shape == (cfg.chunk, 14)
    # The actions move: a comparison of two constant chunks would prove little.
    assert np.ptp(want) > 1e-3, want
    # f32 both sides: ~1e-7 here; the committed trained checkpoint, a larger model, meets 1e-4
    # (models/tests/trained_checkpoint.rs).
    worst = float(np.abs(got - want).max())
    assert worst <= 1e-5, f"worst |midmoe - PyTorch| = {worst}"
