"""Stage 1: each expert trained on its relabelled targets, then frozen (the seed's stage 1).

All experts of the config train side by side (each its own ResNet and head, one optimiser,
the sum of their losses), so the frames are read once. Per kind, in the heads' decoded
units (python/midmoe_ref/model.py `decode_head`):
  bbox2d       10 * L1 on the normalised corners
  trace2d      10 * L1 on the normalised points (targets clamped to the sigmoid's range)
  trace_depth  10 * L1 on the points + L1 on the depth (m)
  grasp        10 * L1 on centroid and offset (m) + (1 - |<q, q*>|)
A frame without a target for a kind (NaN: unseen box, undefined trace, no grasp in the
episode) adds nothing to that kind's loss. Augmentation: colour jitter only (a shift would
move the geometric targets).

Writes OUT/experts.safetensors: a whole policy checkpoint whose experts are the EMA of the
trained ones and whose other weights are the deterministic init (`midmoe weights` reads
its experts; `policy_trained` is false, so midmoe treats it as untrained).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from midmoe_ref.init import init_module
from midmoe_ref.model import Policy

from . import checkpoint, data, loop

W_POINT = 10.0
UV_EPS = 1e-3


def kind_loss(kind: str, raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor | None:
    """Mean loss over the rows of `target` that are finite; None when none is."""
    ok = torch.isfinite(target.reshape(target.shape[0], -1)).all(dim=1)
    if not ok.any():
        return None
    raw, target = raw[ok], target[ok]
    b = raw.shape[0]
    if kind == "bbox2d":
        return W_POINT * (torch.sigmoid(raw) - target).abs().mean()
    if kind == "trace2d":
        uv = torch.sigmoid(raw).view(b, -1, 2)
        return W_POINT * (uv - target.clamp(UV_EPS, 1 - UV_EPS)).abs().mean()
    if kind == "trace_depth":
        r = raw.view(b, -1, 3)
        uv = torch.sigmoid(r[..., :2])
        return (W_POINT * (uv - target[..., :2].clamp(UV_EPS, 1 - UV_EPS)).abs().mean()
                + (r[..., 2] - target[..., 2]).abs().mean())
    if kind == "grasp":
        q = F.normalize(raw[:, 6:10], dim=1)
        return (W_POINT * (raw[:, :6] - target[:, :6]).abs().mean()
                + (1 - (q * target[:, 6:10]).sum(1).abs()).mean())
    raise data.DataError(f"expert kind {kind!r}: no stage-1 loss is defined for it")


class Stage1Data:
    def __init__(self, episodes: list[data.Episode], cfg):
        self.cfg = cfg
        self.cams = sorted({e.camera for e in cfg.experts})
        self.frames = {c: torch.from_numpy(np.concatenate([ep.images[:, c] for ep in episodes]))
                       for c in self.cams}
        self.targets = [torch.from_numpy(np.concatenate(
            [ep.targets[f"{e.kind}@{e.camera}"] for ep in episodes])) for e in cfg.experts]
        self.n = sum(ep.frames for ep in episodes)

    def inputs(self, idx, gen, augment: bool) -> dict[int, torch.Tensor]:
        out = {}
        for c in self.cams:
            x = loop.to_input(self.frames[c][idx], self.cfg.mean, self.cfg.std)
            if augment:
                x = loop.colour_jitter(x, 0.2, gen)
            out[c] = loop.normalise_image(x, self.cfg.mean, self.cfg.std)
        return out


def losses(experts, d: Stage1Data, idx, gen, augment: bool):
    x = d.inputs(idx, gen, augment)
    total, info = 0.0, {}
    for j, (e, expert) in enumerate(zip(d.cfg.experts, experts)):
        raw = expert.forward_all(x[e.camera])["head"]
        l = kind_loss(e.kind, raw, d.targets[j][idx])
        if l is not None:
            total = total + l
            info[f"loss_{j}_{e.kind}"] = float(l.item())
    return total, info


def run(args, cfg, config_toml: str) -> dict:
    loop.seed_everything(args.seed, args.threads)
    names = [n for n in data.episode_files(args.dataset)]
    stems = [data.os.path.splitext(data.os.path.basename(n))[0] for n in names]
    train_names, val_names = data.split_by_episode(stems, args.val_fraction, args.seed)
    kinds = [(e.kind, e.camera) for e in cfg.experts]
    if not kinds:
        raise data.DataError("the config has no experts: stage 1 has nothing to train")

    def load(stem_list):
        eps = []
        for stem in stem_list:
            ep = data.load_episode(names[stems.index(stem)], cfg.n_cameras, (cfg.height, cfg.width))
            data.expert_targets(ep, args.labels, kinds)
            eps.append(ep)
        return eps

    train, val = load(train_names), load(val_names)
    dtrain, dval = Stage1Data(train, cfg), Stage1Data(val or train, cfg)
    policy = Policy(cfg)
    init_module(policy)
    experts = policy.experts
    val_idx = np.arange(dval.n)[:: max(1, dval.n // 512)]

    def step_fn(idx, gen):
        return losses(experts, dtrain, torch.as_tensor(idx), gen, augment=True)

    @torch.no_grad()
    def val_fn(module):
        module.eval()
        loss, _ = losses(module, dval, torch.as_tensor(val_idx), None, augment=False)
        return float(loss)

    describe = {"stage": 1, "config": config_toml, "train": train_names, "seed": args.seed,
                "batch": args.batch, "steps": args.steps, "lr": args.lr}
    lc = loop.LoopConfig(out=args.out, steps=args.steps, batch=args.batch, lr=args.lr,
                         weight_decay=1e-4, warmup=min(200, args.steps // 10 + 1),
                         ema_decay=0.995, eval_every=args.eval_every,
                         checkpoint_every=args.checkpoint_every, seed=args.seed,
                         time_budget_s=None if args.time_budget_min is None else args.time_budget_min * 60)
    tl = loop.TrainingLoop(lc, experts, experts.parameters(), dtrain.n, step_fn, val_fn, describe)
    result = tl.run()
    # The export: the EMA experts in the deterministic policy.
    policy.experts.load_state_dict(tl.ema.module.state_dict())
    per_kind = _val_per_kind(tl.ema.module, dval, val_idx)
    trained = {"stage": 1, "variant": "experts", "policy_trained": False,
               "experts": [e.kind for e in cfg.experts], "steps": result["step"],
               "finished": result["finished"], "seed": args.seed,
               "dataset": _dataset_meta(args.dataset, train, val),
               "val_loss_per_expert": per_kind}
    path = data.os.path.join(args.out, "experts.safetensors")
    checkpoint.export(policy.state_dict(), path, config_toml, trained)
    return {"checkpoint": path, **result, "val_loss_per_expert": per_kind}


@torch.no_grad()
def _val_per_kind(experts, d: Stage1Data, idx) -> dict:
    experts.eval()
    _, info = losses(experts, d, torch.as_tensor(idx), None, augment=False)
    return info


def _dataset_meta(path, train, val) -> dict:
    tasks = sorted({str(ep.attrs.get("task", "?")) for ep in train + val})
    return {"path": path, "tasks": tasks, "train_episodes": [e.name for e in train],
            "val_episodes": [e.name for e in val],
            "train_frames": int(sum(e.frames for e in train)),
            "val_frames": int(sum(e.frames for e in val))}
