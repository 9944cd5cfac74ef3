#!/usr/bin/env python3
"""PyTorch eager reference (python/midmoe_ref) of a midmoe model on one CUDA GPU, timed at
the shapes `midmoe bench` uses: camera trunks, experts, the encoder, the observation (all of
it), one denoise step and the DDIM loop. Writes JSON in `midmoe bench --json`'s shape.

    python3 scripts/bench/torch_policy_gpu.py --config models/configs/paper.toml \
        --runs 10 --json target/gpu_check/torch_paper.json

Weights are PyTorch's default init (timing does not depend on values). f32 throughout, TF32
off unless --tf32, so the kernels do the arithmetic the WGSL backend does. No network.
"""
import argparse
import json
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python"))
from midmoe_ref import load_toml  # noqa: E402
from midmoe_ref.model import Policy  # noqa: E402


def ddim_tables(cfg, device):
    """alphas_cumprod and the "leading" timesteps of diffusers' DDIMScheduler (linear betas,
    set_alpha_to_one), enough for the deterministic (eta = 0) epsilon step."""
    dc = cfg.diffusion
    betas = torch.linspace(dc.beta_start, dc.beta_end, dc.train_steps, dtype=torch.float32)
    alphas = torch.cumprod(1.0 - betas, dim=0).to(device)
    ratio = dc.train_steps // dc.inference_steps
    steps = [i * ratio + dc.steps_offset for i in reversed(range(dc.inference_steps))]
    return alphas, steps, ratio


def timer(runs, fn):
    """p50, p99, max in ms of `fn` over `runs` calls after 3 warm-up calls (CUDA events)."""
    for _ in range(3):
        fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(runs):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end))
    times.sort()
    pick = lambda q: times[min(len(times) - 1, int(q * len(times)))]  # noqa: E731
    return {"p50_ms": pick(0.5), "p99_ms": pick(0.99), "max_ms": times[-1]}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="models/configs/paper.toml")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--json")
    ap.add_argument("--tf32", action="store_true")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("torch: no CUDA device", file=sys.stderr)
        return 2
    torch.backends.cuda.matmul.allow_tf32 = args.tf32
    torch.backends.cudnn.allow_tf32 = args.tf32
    torch.backends.cudnn.benchmark = True
    dev = torch.device("cuda")
    cfg = load_toml(args.config)
    policy = Policy(cfg).to(dev).eval()
    g = torch.Generator(device="cpu").manual_seed(0)
    cams = [torch.rand(1, 3, cfg.height, cfg.width, generator=g).to(dev)
            for _ in range(cfg.n_cameras)]
    exps = [torch.rand(1, 3, e.height, e.width, generator=g).to(dev) for e in cfg.experts]
    qpos = torch.zeros(1, cfg.qpos_dim, device=dev)
    noise = torch.randn(1, cfg.chunk, cfg.action_dim, generator=g).to(dev)
    alphas, steps, ratio = ddim_tables(cfg, dev)
    res = {}
    with torch.inference_mode():
        def trunks():
            for cam, x in zip(policy.cameras, cams):
                cam.input_proj(cam.trunk(x).flatten(2).transpose(1, 2))
        res["trunks"] = timer(args.runs, trunks)
        for j, (expert, x) in enumerate(zip(policy.experts, exps)):
            res[f"expert{j}_f32"] = timer(args.runs, lambda e=expert, x=x: e.forward_all(x))
        obs = policy.encode_all(cams, exps, qpos)
        enc_in, m = obs["encoder_input"], obs["M"]
        res["encoder"] = timer(args.runs, lambda: policy.encoder(enc_in))
        res["observation"] = timer(args.runs, lambda: policy.encode_all(cams, exps, qpos))
        res["denoise_step"] = timer(args.runs, lambda: policy.denoise(m, noise, steps[0]))

        def ddim_loop(m=m):
            x = noise
            for t in steps:
                eps = policy.denoise(m, x, t)
                a_t = alphas[t]
                prev = t - ratio
                a_prev = alphas[prev] if prev >= 0 else torch.ones((), device=dev)
                x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
                x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
            return x
        res["ddim_loop"] = timer(args.runs, ddim_loop)
        # The whole inference, as midmoe's policy_inference: trunks, experts, encoder,
        # fusion, then the DDIM loop on that observation.
        res["policy_inference"] = timer(
            args.runs, lambda: ddim_loop(policy.encode_all(cams, exps, qpos)["M"]))
    name = torch.cuda.get_device_name(0)
    print(f"torch {torch.__version__} eager on {name}, f32 (TF32 {'on' if args.tf32 else 'off'}),"
          f" {args.runs} runs after warm-up")
    print(f"{'module':<18} {'p50 ms':>10} {'p99 ms':>10} {'max ms':>10}")
    for k, v in res.items():
        print(f"{k:<18} {v['p50_ms']:>10.3f} {v['p99_ms']:>10.3f} {v['max_ms']:>10.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"model": cfg.name, "backend": "torch-cuda", "adapter": name,
                       "tf32": args.tf32, "modules": res}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
