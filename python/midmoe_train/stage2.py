"""Stage 2: the policy end to end with the DDPM noise-prediction loss, each sample weighted
by its self-consistency weight (the seed's Algorithm 1; `--unweighted` drops the weights).

- The frozen stage-1 experts run once over every frame (eval mode, no augmentation); their
  pooled features are cached in OUT/expert_cache.pt, and only each expert's `embed` (its
  token projection, part of the policy) trains here. `--no-experts` is the plain
  diffusion-policy baseline (the same policy with no expert tokens).
- Camera frames: random shifts (4 px) and colour jitter. Joints and actions are
  normalised with statistics of the training episodes (data.statistics), stored in the
  checkpoint's `normalization.*` tensors.
- The loss: x0 = the normalised chunk of actions t .. t+chunk-1 (the last one repeated past
  the episode's end), t ~ U{0 .. train_steps-1}, x_t = sqrt(a_t) x0 + sqrt(1-a_t) eps with
  the config's own schedule (diffusers' DDIMScheduler.add_noise), loss_i = mean (eps_hat -
  eps)^2, loss = sum w_i loss_i / sum w_i.
- `--state-only`: a check that the recipe learns at all: the decoder attends to the joint
  token alone (no cameras, no experts). It is not a deployable model and is not exported.
"""
from __future__ import annotations

import os

import numpy as np
import torch

from midmoe_ref.init import init_module
from midmoe_ref.model import Policy, make_scheduler

from . import checkpoint, data, loop


class Stage2Data:
    def __init__(self, episodes: list[data.Episode], cfg, stats: dict, weighted: bool):
        self.cfg = cfg
        self.frames = torch.from_numpy(np.concatenate([ep.images for ep in episodes]))  # [N,k,H,W,3]
        q = np.concatenate([ep.qpos for ep in episodes])
        chunks = np.concatenate([data.action_chunks(ep.action, cfg.chunk) for ep in episodes])
        self.qpos = torch.from_numpy(
            (q - stats["normalization.qpos.offset"]) / stats["normalization.qpos.scale"]).float()
        self.actions = torch.from_numpy(
            (chunks - stats["normalization.action.offset"]) / stats["normalization.action.scale"]
        ).float()
        if weighted:
            self.weight = torch.from_numpy(np.concatenate([ep.weight for ep in episodes]))
        else:
            self.weight = torch.ones(len(q))
        self.n = len(q)
        self.pooled: torch.Tensor | None = None   # [N, n_experts, C]

    def cameras(self, idx, gen, augment: bool) -> list[torch.Tensor]:
        out = []
        for c in range(self.cfg.n_cameras):
            x = loop.to_input(self.frames[idx, c], self.cfg.mean, self.cfg.std)
            if augment:
                x = loop.colour_jitter(loop.random_shift(x, 4, gen), 0.2, gen)
            out.append(loop.normalise_image(x, self.cfg.mean, self.cfg.std))
        return out


@torch.no_grad()
def cache_expert_features(policy: Policy, d: Stage2Data, batch: int = 256) -> torch.Tensor:
    cfg = policy.cfg
    policy.experts.eval()
    out = torch.empty(d.n, len(cfg.experts), policy.experts[0].trunk.out_channels)
    for s in range(0, d.n, batch):
        idx = torch.arange(s, min(d.n, s + batch))
        for j, (e, expert) in enumerate(zip(cfg.experts, policy.experts)):
            x = loop.normalise_image(loop.to_input(d.frames[idx, e.camera], cfg.mean, cfg.std),
                                     cfg.mean, cfg.std)
            out[idx, j] = expert.trunk(x).mean(dim=(2, 3))
    return out


def noise_loss(policy: Policy, d: Stage2Data, idx, gen, augment: bool, alphas: torch.Tensor,
               state_only: bool, weighted: bool = True):
    cfg = policy.cfg
    b = len(idx)
    q = d.qpos[idx]
    if state_only:
        m = policy.encoder(policy.proprio(q)[:, None, :])
    else:
        pooled = None if d.pooled is None else [d.pooled[idx, j] for j in range(len(cfg.experts))]
        m = policy.encode_all(d.cameras(idx, gen, augment), [], q, expert_pooled=pooled)["M"]
    x0 = d.actions[idx]
    t = torch.randint(0, len(alphas), (b,), generator=gen)
    eps = torch.randn(x0.shape, generator=gen)
    a = alphas[t].view(b, 1, 1)
    xt = a.sqrt() * x0 + (1 - a).sqrt() * eps
    eps_hat = policy.decoder(xt, t.to(torch.float32), m)
    per = ((eps_hat - eps) ** 2).mean(dim=(1, 2))
    w = d.weight[idx] if weighted else torch.ones(b)
    return (w * per).sum() / w.sum().clamp_min(1e-8)


def run(args, cfg, config_toml: str) -> dict:
    loop.seed_everything(args.seed, args.threads)
    if args.no_experts or args.state_only:
        cfg.experts = []
    names = data.episode_files(args.dataset)
    stems = [os.path.splitext(os.path.basename(n))[0] for n in names]
    train_names, val_names = data.split_by_episode(stems, args.val_fraction, args.seed)
    weighted = not args.unweighted and bool(cfg.experts) and not args.state_only

    def load(stem_list, with_weights):
        eps = []
        for stem in stem_list:
            ep = data.load_episode(names[stems.index(stem)], cfg.n_cameras, (cfg.height, cfg.width))
            if with_weights:
                data.attach_weights(ep, args.weights)
            eps.append(ep)
        return eps

    if weighted and not args.weights:
        raise data.DataError("stage 2 weights samples by self-consistency: give --weights DIR "
                             "(`midmoe weights --out DIR`), or --unweighted")
    train, val = load(train_names, weighted), load(val_names, False)
    stats = data.statistics(train)
    dtrain = Stage2Data(train, cfg, stats, weighted)
    dval = Stage2Data(val or train, cfg, stats, False)

    policy = Policy(cfg)
    init_module(policy)
    for k, v in stats.items():
        policy.get_buffer(k).copy_(torch.from_numpy(v))
    if cfg.experts:
        if not args.experts:
            raise data.DataError("the config has experts: give --experts OUT/experts.safetensors "
                                 "(stage 1), or --no-experts for the baseline")
        sd = checkpoint.load_tensors(args.experts)
        ex = {k[len("experts."):]: v for k, v in sd.items() if k.startswith("experts.")}
        try:
            policy.experts.load_state_dict(ex, strict=True)
        except RuntimeError as e:
            raise data.DataError(f"{args.experts}: its experts do not fit the config: {e}") from None
        for p in policy.experts.parameters():
            p.requires_grad_(False)
        for expert in policy.experts:
            for p in expert.embed.parameters():
                p.requires_grad_(True)
        cache = os.path.join(args.out, "expert_cache.pt")
        os.makedirs(args.out, exist_ok=True)
        key = {"experts": os.path.getsize(args.experts), "train": train_names, "val": val_names}
        got = torch.load(cache, weights_only=False) if os.path.exists(cache) else None
        if got is None or got["key"] != key:
            got = {"key": key, "train": cache_expert_features(policy, dtrain),
                   "val": cache_expert_features(policy, dval)}
            loop.atomic_save(got, cache)
        dtrain.pooled, dval.pooled = got["train"], got["val"]

    sched = make_scheduler(cfg)
    alphas = sched.alphas_cumprod.to(torch.float32)
    val_idx = np.arange(dval.n)[:: max(1, dval.n // 512)]

    def step_fn(idx, gen):
        return noise_loss(policy, dtrain, torch.as_tensor(idx), gen, True, alphas,
                          args.state_only), {}

    @torch.no_grad()
    def val_fn(module):
        module.eval()
        gen = torch.Generator().manual_seed(12345)  # the same noise every evaluation
        return float(noise_loss(module, dval, torch.as_tensor(val_idx), gen, False, alphas,
                                args.state_only, weighted=False))

    # The expert trunks never run here (their features are cached), so their BatchNorm
    # statistics stay as stage 1 left them.
    params = [p for p in policy.parameters() if p.requires_grad]
    variant = "state-only" if args.state_only else ("no-experts" if not cfg.experts else "moe")
    describe = {"stage": 2, "variant": variant, "weighted": weighted, "config": config_toml,
                "train": train_names, "seed": args.seed, "batch": args.batch,
                "steps": args.steps, "lr": args.lr}
    lc = loop.LoopConfig(out=args.out, steps=args.steps, batch=args.batch, lr=args.lr,
                         weight_decay=1e-4, warmup=min(500, args.steps // 10 + 1),
                         ema_decay=0.999, eval_every=args.eval_every,
                         checkpoint_every=args.checkpoint_every, seed=args.seed,
                         time_budget_s=None if args.time_budget_min is None else args.time_budget_min * 60)
    tl = loop.TrainingLoop(lc, policy, params, dtrain.n, step_fn, val_fn, describe)
    result = tl.run()
    out = {**result, "variant": variant}
    if args.state_only:
        return out
    ema = tl.ema.module
    trained = {"stage": 2, "variant": variant, "policy_trained": True, "weighted": weighted,
               "experts": [e.kind for e in cfg.experts], "steps": result["step"],
               "finished": result["finished"], "seed": args.seed, "batch": args.batch,
               "dataset": {"path": args.dataset,
                           "tasks": sorted({str(e.attrs.get("task", "?")) for e in train + val}),
                           "train_episodes": train_names, "val_episodes": val_names,
                           "train_frames": dtrain.n, "val_frames": dval.n},
               "final_val_loss": float(val_fn(ema)),
               "observation_horizon": 1, "action_horizon": cfg.chunk}
    path = os.path.join(args.out, "policy.safetensors")
    toml_text = config_toml if cfg.experts or not args.no_experts else no_experts_toml(config_toml)
    checkpoint.export(ema.state_dict(), path, toml_text, trained)
    out["checkpoint"] = path
    return out


def no_experts_toml(config_toml: str) -> str:
    """The config's TOML without its [[experts]] tables (the baseline's own config)."""
    out, skipping = [], False
    for line in config_toml.splitlines():
        s = line.strip()
        if s == "[[experts]]":
            skipping = True
            continue
        if skipping and s.startswith("[") and s != "[[experts]]":
            skipping = False
        if not skipping:
            out.append(line)
    text = "\n".join(out) + "\n"
    return text.replace('name = "sim"', 'name = "sim-no-experts"', 1) if 'name = "sim"' in text else text
