#!/usr/bin/env python3
"""Golden files for the Rust models: the PyTorch reference (python/midmoe_ref) run on
deterministic inputs with deterministic weights (models/ARCHITECTURE.md).

Environment (outside the repo; ~5.6 GB, torch from PyPI is the CUDA build and runs on CPU):

    python3 -m venv target/torch-venv
    target/torch-venv/bin/pip install torch torchvision safetensors numpy diffusers pytest
    target/torch-venv/bin/python scripts/golden/make_goldens.py          # from the repo root

Versions used for the committed files: Python 3.11.7, torch 2.15.0+cu132 (run on CPU),
torchvision 0.29.2, diffusers 0.43.0, safetensors 0.8.0, numpy 2.4.6 (the exact versions are
also recorded in each manifest.json).

Writes (nothing random, no torch.manual_seed: every input and weight comes from the
name-seeded FNV-1a -> SplitMix64 formula in python/midmoe_ref/init.py):
  models/tests/golden/tiny/      the `tiny` policy: inputs, every module's output, a decoder
                                 forward, a 5-step DDIM loop, weights.safetensors, manifest.json
  models/tests/golden/resnet18/  torchvision resnet18 (deterministic params + BN stats, eval):
                                 input, layer1 map, 512-d pooled features, manifest.json
and asserts that the generalised trunk (base_width 64, basic [2,2,2,2]) loads torchvision
resnet18's state dict strictly and gives bit-identical layer4 output (also names/shapes for
resnet34 / resnet50 and a resnet50 forward).
"""
from __future__ import annotations

import json
import os
import platform
import re
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
sys.path.insert(0, os.path.join(ROOT, "python"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torchvision  # noqa: E402
import diffusers  # noqa: E402
import safetensors  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from midmoe_ref import config as C  # noqa: E402
from midmoe_ref.export import save, torchvision_trunk_state_dict  # noqa: E402
from midmoe_ref.init import (fnv1a64, init_module, make_tensor, splitmix64_values,  # noqa: E402
                             uniform_python, deterministic_state_dict, kind_from_name,
                             module_kinds)
from midmoe_ref.model import Policy, ResNetTrunk, make_scheduler  # noqa: E402

GOLDEN = os.path.join(ROOT, "models", "tests", "golden")
TIMESTEP = 37           # the single decoder forward's timestep (not a DDIM step on purpose)
FRAME_HW = (48, 64)     # camera frames are 48x64, the model's 64x64: resize is exercised


def versions() -> dict[str, str]:
    return {"python": platform.python_version(), "torch": torch.__version__,
            "torchvision": torchvision.__version__, "diffusers": diffusers.__version__,
            "safetensors": safetensors.__version__, "numpy": np.__version__}


class Writer:
    def __init__(self, directory: str):
        self.dir = directory
        os.makedirs(directory, exist_ok=True)
        for f in os.listdir(directory):          # stale files from an older layout
            if f.endswith((".npy", ".safetensors", ".json", ".toml")):
                os.remove(os.path.join(directory, f))
        self.files: dict[str, dict] = {}

    def npy(self, name: str, a, what: str) -> np.ndarray:
        if isinstance(a, torch.Tensor):
            a = a.detach().cpu().numpy()
        a = np.asarray(a)
        dt = {np.dtype(np.float32): "<f4", np.dtype(np.float64): "<f4",
              np.dtype(np.uint8): "|u1", np.dtype(np.int64): "<i8"}[a.dtype]
        a = np.ascontiguousarray(a.astype(dt))
        np.save(os.path.join(self.dir, name + ".npy"), a, allow_pickle=False)
        self.files[name + ".npy"] = {"shape": list(a.shape), "dtype": a.dtype.name, "what": what}
        return a

    def other(self, fname: str, what: str, **extra) -> None:
        self.files[fname] = {"what": what, **extra}

    def manifest(self, **top) -> None:
        for f, info in self.files.items():
            info["bytes"] = os.path.getsize(os.path.join(self.dir, f))
        doc = {**top, "versions": versions(), "files": self.files}
        text = json.dumps(doc, indent=1)
        # flat lists on one line: [1, 2, 3] rather than one number a line
        text = re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)
        with open(os.path.join(self.dir, "manifest.json"), "w") as fh:
            fh.write(text + "\n")

    def total_bytes(self) -> int:
        return sum(os.path.getsize(os.path.join(self.dir, f)) for f in os.listdir(self.dir))


def init_reference_values() -> dict:
    name, shape = "conv1.weight", [4, 3, 7, 7]
    seed = fnv1a64(name)
    first = make_tensor(name, shape, "weight").reshape(-1)[:4]
    return {
        "name": name, "shape": shape, "kind": "weight (s / sqrt(147))",
        "fnv1a64": f"0x{seed:016x}",
        "splitmix64_first3": [f"0x{v:016x}" for v in splitmix64_values(seed, 3)],
        "u_first3_f64": [float(x) for x in uniform_python(name, 3)],
        "values_first4_f32": [float(x) for x in first],
        "values_first4_f32_bits": [f"0x{int(x):08x}" for x in first.view(np.uint32)],
        "check_fnv1a64('a')": f"0x{fnv1a64('a'):016x}",
        "check_splitmix64(seed=0)_first": f"0x{splitmix64_values(0, 1)[0]:016x}",
    }


# ------------------------------------------------------------------------------------------
def check_torchvision_structure() -> None:
    """Generalised trunk == torchvision ResNet (names, shapes, and forward bits)."""
    x = torch.from_numpy(make_tensor("input", [1, 3, 64, 64], "data"))
    for ctor, block, layers, run in ((torchvision.models.resnet18, "basic", [2, 2, 2, 2], True),
                                     (torchvision.models.resnet34, "basic", [3, 4, 6, 3], False),
                                     (torchvision.models.resnet50, "bottleneck", [3, 4, 6, 3], True)):
        tv = ctor().eval()
        trunk = ResNetTrunk(C.TrunkConfig(block=block, layers=layers, base_width=64)).eval()
        tv_sd = torchvision_trunk_state_dict(tv)
        ours = trunk.state_dict()
        assert list(ours.keys()) == list(tv_sd.keys()), ctor.__name__
        assert all(ours[k].shape == tv_sd[k].shape for k in ours), ctor.__name__
        for k, v in ours.items():      # the name-only rule agrees with the module types
            assert kind_from_name(k, v.shape) == module_kinds(trunk)[k], k
        if run:
            init_module(tv)
            trunk.load_state_dict(torchvision_trunk_state_dict(tv), strict=True)
            with torch.no_grad():
                a = trunk(x)
                t = tv
                b = t.layer4(t.layer3(t.layer2(t.layer1(t.maxpool(t.relu(t.bn1(t.conv1(x))))))))
                assert torch.equal(a, b), ctor.__name__
                tv.fc = torch.nn.Identity()
                assert torch.allclose(a.mean(dim=(2, 3)), tv(x), rtol=0, atol=1e-6)
        print(f"  generalised trunk == torchvision {ctor.__name__}: names, shapes"
              + (", forward bits" if run else ""))


def make_resnet18() -> None:
    w = Writer(os.path.join(GOLDEN, "resnet18"))
    tv = torchvision.models.resnet18().eval()
    init_module(tv)
    # the deterministic values really are what the model holds (params AND BN statistics)
    for k, v in deterministic_state_dict(tv).items():
        assert np.array_equal(tv.state_dict()[k].numpy(), v), k
    x = torch.from_numpy(make_tensor("input", [1, 3, 64, 64], "data"))
    tv.fc = torch.nn.Identity()
    with torch.no_grad():
        t = tv
        l1 = t.layer1(t.maxpool(t.relu(t.bn1(t.conv1(x)))))
        feats = tv(x)[0]
    w.npy("input", x, "the input: make_tensor('input', [1,3,64,64], 'data'), s = 2u-1, NCHW")
    w.npy("layer1", l1[0], "layer1 output feature map [64,16,16] (batch dim dropped)")
    w.npy("features", feats, "global-average-pooled layer4 features [512] "
          "(torchvision resnet18 with fc = Identity, eval mode)")
    w.manifest(model="torchvision.models.resnet18() (eval), every state-dict entry incl. BN "
               "running_mean/var and num_batches_tracked from the deterministic init formula "
               "(fc.* too, unused); weights not committed: regenerate them by name",
               n_state_dict_entries=len(tv.state_dict()), init_reference=init_reference_values())
    print(f"  resnet18: {w.total_bytes()} bytes")


def make_tiny() -> None:
    w = Writer(os.path.join(GOLDEN, "tiny"))
    cfg = C.tiny()
    assert C.from_dict(__import__("tomllib").loads(C.to_toml(cfg))) == cfg
    with open(os.path.join(w.dir, "config.toml"), "w") as fh:
        fh.write(C.to_toml(cfg))
    w.other("config.toml", "the tiny config in the TOML layout python/midmoe_ref/config.py reads")

    p = Policy(cfg).eval()
    init_module(p)
    det = deterministic_state_dict(p)
    for k, v in p.state_dict().items():
        assert kind_from_name(k, v.shape) == module_kinds(p)[k], k
        assert np.array_equal(v.numpy(), det[k]), k

    frames = [make_tensor(f"input.camera.{i}", [*FRAME_HW, 3], "data_uint8")
              for i in range(cfg.n_cameras)]
    qpos = make_tensor("input.qpos", [cfg.qpos_dim], "data")
    noisy = make_tensor("input.noisy_actions", [cfg.chunk, cfg.action_dim], "data")
    for i, f in enumerate(frames):
        w.npy(f"input_camera{i}", f, f"camera {i} frame, uint8 HWC RGB {FRAME_HW[0]}x{FRAME_HW[1]}: "
              f"floor(256*u) of make_tensor('input.camera.{i}', [48,64,3])")
    w.npy("input_qpos", qpos, "qpos [14]: s of 'input.qpos'")
    w.npy("input_noisy_actions", noisy, "noisy action chunk [10,14]: s of 'input.noisy_actions'; "
          "the decoder forward's input and the DDIM loop's starting sample")
    w.npy("input_timestep", np.array([TIMESTEP], dtype=np.int64), "the decoder forward's timestep")

    with torch.no_grad():
        o = p.encode_frames(frames, qpos)
        for i in range(cfg.n_cameras):
            w.npy(f"cam{i}_preprocessed", o["cam_pre"][i],
                  f"camera {i} preprocessed: /255, CHW, bilinear 48x64->64x64, ImageNet normalise")
            w.npy(f"cam{i}_feature", o["cam_feature"][i][0],
                  f"cameras.{i}.trunk layer4 feature map [C=32,2,2]")
            w.npy(f"cam{i}_tokens", o["cam_tokens"][i][0],
                  f"camera {i} tokens [4,32]: input_proj(feature, (y,x) row-major) "
                  f"+ token_pos_embed + camera_embed[{i}]")
        for j, e in enumerate(cfg.experts):
            # the expert's own preprocessing (camera e.camera at e.height x e.width) is the
            # same as the camera's in tiny: assert rather than store it again
            assert torch.equal(o["expert_pre"][j], o["cam_pre"][e.camera])
            r = o["expert"][j]
            w.npy(f"expert{j}_feature", r["feature"][0], f"experts.{j}.trunk layer4 map [32,2,2]")
            w.npy(f"expert{j}_pooled", r["pooled"][0], f"expert {j} ({e.kind}) global average pool [32]")
            w.npy(f"expert{j}_head", r["head"][0], f"expert {j} ({e.kind}) raw head output "
                  f"[{e.out_dim}] (what the robustness probe perturbs)")
            w.npy(f"expert{j}_decoded", r["decoded"][0], f"expert {j} ({e.kind}) decoded head "
                  + ("(sigmoid: u_min, v_min, u_max, v_max)" if e.kind == "bbox2d"
                     else "(sigmoid, [P=10, (u, v)])"))
            w.npy(f"expert{j}_embed", r["embed"][0], f"expert {j} embedding R_{j} [32]")
        w.npy("proprio_token", o["proprio_token"][0], "proprio.fc2(GELU(proprio.fc1(qpos))) [32]")
        w.npy("expert_tokens", o["expert_tokens"][0], "E = R_j + expert_type_embed[j], [k=2,32]")
        w.npy("encoder_input", o["encoder_input"][0],
              "encoder input [17,32]: proprio token; camera 0..3 tokens (4 each)")
        w.npy("memory", o["memory"][0], "encoder memory = encoder.norm(layers(x)) [17,32]")
        w.npy("fusion_z", o["fusion_z"][0], "moe z = E + fusion.self_attn(fusion.norm1(E)) [2,32]")
        w.npy("fusion_f", o["fusion_f"][0],
              "moe f = z + fusion.cross_attn(fusion.norm2(z), memory) [2,32]")
        w.npy("M", o["M"][0], "fused memory M = [memory; f] [19,32] (decoder cross-attention)")

        m = o["M"]
        d = p.decoder.forward_all(torch.from_numpy(noisy)[None],
                                  torch.tensor([TIMESTEP], dtype=torch.float32), m)
        assert torch.equal(d["out"], p.denoise(m, torch.from_numpy(noisy)[None], TIMESTEP))
        w.npy("decoder_sinusoid", d["sinusoid"][0], f"sinusoidal timestep embedding [32] of t={TIMESTEP}")
        w.npy("decoder_temb", d["temb"][0], "decoder.time_mlp(sinusoid) [32]")
        w.npy("decoder_out", d["out"][0], f"one decoder forward: model output (epsilon) [10,14] "
              f"for input_noisy_actions at t={TIMESTEP} with M")

        sched = make_scheduler(cfg)
        assert sched.init_noise_sigma == 1.0
        rec: list = []
        final = p.sample(m, torch.from_numpy(noisy)[None], sched, record=rec)
        ts = [int(t) for t in sched.timesteps]
        assert ts == [40, 30, 20, 10, 0], ts
        w.npy("ddim_timesteps", np.array(ts, dtype=np.int64), "DDIM timesteps used, in order")
        w.npy("ddim_alphas_cumprod", sched.alphas_cumprod, "diffusers alphas_cumprod [50] (f32)")
        w.npy("ddim_model_outputs", torch.stack([e[0] for _, e, _ in rec]),
              "model output (epsilon) at each DDIM step [5,10,14]")
        w.npy("ddim_samples", torch.stack([x[0] for _, _, x in rec]),
              "sample after each DDIM step (prev_sample) [5,10,14]; the last is the final actions")
        w.npy("ddim_final_actions", final[0], "final actions [10,14] after the 5-step DDIM loop "
              "from input_noisy_actions")

        # the other fusion variants, same weights (same names; they lack fusion.*)
        for fusion in ("concat", "early"):
            vc = C.tiny()
            vc.fusion = fusion
            v = Policy(vc).eval()
            sd = {k: t for k, t in p.state_dict().items() if not k.startswith("fusion.")}
            v.load_state_dict(sd, strict=True)
            vo = v.encode_frames(frames, qpos)
            vd = v.denoise(vo["M"], torch.from_numpy(noisy)[None], TIMESTEP)
            if fusion == "concat":
                assert torch.equal(vo["memory"], o["memory"])
                w.npy("concat_M", vo["M"][0], "concat fusion: M = [memory; E] [19,32]")
            else:
                w.npy("early_encoder_input", vo["encoder_input"][0],
                      "early fusion: encoder input [19,32] = [proprio; cameras; E]")
                w.npy("early_M", vo["M"][0], "early fusion: M = memory (over 19 tokens) [19,32]")
            w.npy(f"{fusion}_decoder_out", vd[0],
                  f"{fusion} fusion: decoder output at t={TIMESTEP} for input_noisy_actions [10,14]")

    wpath = os.path.join(w.dir, "weights.safetensors")
    # one metadata key only: safetensors writes metadata in hash order (not reproducible)
    save(p, wpath, metadata={"format": "pt"})
    back = load_file(wpath)
    assert set(back) == set(det) and all(np.array_equal(back[k].numpy(), det[k]) for k in det)
    size = os.path.getsize(wpath)
    assert size < 1_000_000, f"weights.safetensors is {size} bytes"
    w.other("weights.safetensors", "the tiny policy's full state dict written by "
            "safetensors.torch.save_file (f32; num_batches_tracked int64); equal to the "
            "deterministic init formula", n_tensors=len(det),
            n_params=int(sum(v.size for k, v in det.items() if v.dtype == np.float32)))
    w.manifest(config=cfg.to_dict(), decoder_timestep=TIMESTEP, frame_hw=list(FRAME_HW),
               state_dict={k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")}
                           for k, v in p.state_dict().items()},
               init_reference=init_reference_values(),
               notes="batch dim dropped everywhere (batch 1). Expert inputs equal cam0_preprocessed "
                     "(both 64x64 from camera 0). Scheduler: diffusers DDIMScheduler(50 train steps, "
                     "linear 1e-4..0.02, epsilon, clip_sample False, set_alpha_to_one True, "
                     "steps_offset 0, leading), 5 steps, eta 0.")
    total = w.total_bytes()
    print(f"  tiny: {total} bytes (weights.safetensors {size})")
    assert total < 1_500_000, f"tiny goldens are {total} bytes"


def main() -> None:
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    print("versions:", versions())
    print("init reference:", json.dumps(init_reference_values()))
    check_torchvision_structure()
    make_resnet18()
    make_tiny()
    print("done")


if __name__ == "__main__":
    main()
