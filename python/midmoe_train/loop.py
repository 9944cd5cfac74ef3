"""What both stages share: seeding, the EMA, augmentation, the resumable training loop with
its progress bar, loss log (JSON lines) and loss curve (PNG), and the atomic writes.
"""
from __future__ import annotations

import copy
import json
import math
import os
import random
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import torch


def seed_everything(seed: int, threads: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    # Deterministic kernels where torch has them (warn, not fail, where it does not).
    torch.use_deterministic_algorithms(True, warn_only=True)


def atomic_save(obj, path: str) -> None:
    tmp = path + ".partial"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(path: str, text: str) -> None:
    tmp = path + ".partial"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


class Ema:
    """An exponential moving average of a module's trained parameters; the copy that is
    validated and exported. Frozen parameters and buffers (BatchNorm statistics, already
    moving averages; the normalisation statistics) are copied, so they stay bit-exact.
    Decay warms up as (1 + k) / (10 + k), capped at `decay`."""

    def __init__(self, module: torch.nn.Module, decay: float):
        self.module = copy.deepcopy(module).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.decay = decay
        self.updates = 0

    @torch.no_grad()
    def update(self, module: torch.nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        trained = {k for k, p in module.named_parameters() if p.requires_grad}
        src = module.state_dict()
        for k, v in self.module.state_dict().items():
            if k in trained:
                v.mul_(d).add_(src[k].detach(), alpha=1 - d)
            else:
                v.copy_(src[k])

    def state_dict(self) -> dict:
        return {"module": self.module.state_dict(), "updates": self.updates}

    def load_state_dict(self, sd: dict) -> None:
        self.module.load_state_dict(sd["module"])
        self.updates = int(sd["updates"])


# -------------------------------------------------------------------------------------
# Augmentation (training batches only)
# -------------------------------------------------------------------------------------
def random_shift(x: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """[B, C, H, W]: each image shifted by up to `pad` pixels (replicate padding, then a
    random crop back to H x W), as DrQ / Diffusion Policy's crop augmentation."""
    if pad <= 0:
        return x
    b, _, h, w = x.shape
    padded = torch.nn.functional.pad(x, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (b,), generator=gen)
    dy = torch.randint(0, 2 * pad + 1, (b,), generator=gen)
    rows = (dy[:, None] + torch.arange(h)[None, :])                     # [B, H]
    cols = (dx[:, None] + torch.arange(w)[None, :])                     # [B, W]
    bi = torch.arange(b)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[bi, rows[:, :, None], cols[:, None, :]]  # [B, H, W, C]
    return out.permute(0, 3, 1, 2).contiguous()


def colour_jitter(x: torch.Tensor, strength: float, gen: torch.Generator) -> torch.Tensor:
    """[B, 3, H, W] in [0, 1]: per-image brightness, contrast and per-channel gain."""
    if strength <= 0:
        return x
    b = x.shape[0]

    def u(*shape):
        return (torch.rand(*shape, generator=gen) * 2 - 1) * strength

    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * (1 + u(b, 1, 1, 1)) + mean                 # contrast
    x = x * (1 + u(b, 1, 1, 1)) * (1 + 0.5 * u(b, 3, 1, 1))     # brightness, colour
    return x.clamp(0, 1)


def to_input(frames_u8: torch.Tensor, mean, std) -> torch.Tensor:
    """u8 [B, H, W, 3] -> f32 [B, 3, H, W] in [0, 1] (python/midmoe_ref/preprocess.py's
    scaling; the frames are already the config's size, so no resize)."""
    # contiguous NCHW: torch 2.15's CPU conv backward corrupts memory on one thread when
    # handed the permuted (channels-last strided) view.
    return frames_u8.permute(0, 3, 1, 2).contiguous().to(torch.float32) / 255.0


def normalise_image(x: torch.Tensor, mean, std) -> torch.Tensor:
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    return (x - m) / s


# -------------------------------------------------------------------------------------
# The loop
# -------------------------------------------------------------------------------------
@dataclass
class LoopConfig:
    out: str
    steps: int
    batch: int
    lr: float
    weight_decay: float
    warmup: int
    ema_decay: float
    eval_every: int
    checkpoint_every: int
    seed: int
    time_budget_s: float | None = None   # stop (resumably) after this much training


class TrainingLoop:
    """AdamW with linear warm-up and cosine decay; resumes from `out/state.pt` when it
    exists. `step_fn(batch_indices, gen) -> (loss, info)` computes one batch's loss;
    `val_fn(module) -> float` the validation loss with a given (EMA) module."""

    def __init__(self, cfg: LoopConfig, module: torch.nn.Module, params, n_train: int,
                 step_fn: Callable, val_fn: Callable, describe: dict):
        self.cfg, self.module, self.n_train = cfg, module, n_train
        self.step_fn, self.val_fn = step_fn, val_fn
        os.makedirs(cfg.out, exist_ok=True)
        self.opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.ema = Ema(module, cfg.ema_decay)
        self.step = 0
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.order_rng = np.random.default_rng(cfg.seed)
        self.log_path = os.path.join(cfg.out, "log.jsonl")
        self.state_path = os.path.join(cfg.out, "state.pt")
        self.describe = describe
        self.resumed_from = None
        if os.path.exists(self.state_path):
            self._resume()
        else:
            atomic_write_text(self.log_path, "")

    def _resume(self) -> None:
        st = torch.load(self.state_path, weights_only=False)
        if st["describe"] != self.describe:
            diff = sorted(k for k in set(st["describe"]) | set(self.describe)
                          if st["describe"].get(k) != self.describe.get(k))
            raise SystemExit(f"{self.state_path}: made by another run (differs in {diff}); "
                             f"use another --out or delete it")
        self.module.load_state_dict(st["module"])
        self.ema.load_state_dict(st["ema"])
        self.opt.load_state_dict(st["opt"])
        self.step = int(st["step"])
        self.gen.set_state(st["gen"])
        self.order_rng.bit_generator.state = st["order_rng"]
        torch.set_rng_state(st["torch_rng"])
        self.resumed_from = self.step
        # Drop log lines past the checkpoint (written after it, before an interruption).
        lines = [ln for ln in open(self.log_path) if ln.strip()] if os.path.exists(self.log_path) else []
        keep = [ln for ln in lines if json.loads(ln)["step"] <= self.step]
        atomic_write_text(self.log_path, "".join(keep))

    def _save(self) -> None:
        atomic_save({"module": self.module.state_dict(), "ema": self.ema.state_dict(),
                     "opt": self.opt.state_dict(), "step": self.step,
                     "gen": self.gen.get_state(), "order_rng": self.order_rng.bit_generator.state,
                     "torch_rng": torch.get_rng_state(), "describe": self.describe},
                    self.state_path)

    def _lr(self) -> float:
        c = self.cfg
        if self.step < c.warmup:
            return c.lr * (self.step + 1) / c.warmup
        p = (self.step - c.warmup) / max(1, c.steps - c.warmup)
        return c.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, p)))

    def _batches(self) -> Iterator[np.ndarray]:
        # Epochs of a seeded permutation; the position inside the epoch follows the step,
        # so a resumed run draws the batches it would have drawn.
        per_epoch = max(1, self.n_train // self.cfg.batch)
        while True:
            epoch, k = divmod(self.step, per_epoch)
            perm = np.random.default_rng([self.cfg.seed, epoch]).permutation(self.n_train)
            yield perm[k * self.cfg.batch:(k + 1) * self.cfg.batch]

    def _log(self, rec: dict) -> None:
        with open(self.log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def run(self) -> dict:
        from tqdm import tqdm

        c = self.cfg
        start = time.monotonic()
        bar = tqdm(total=c.steps, initial=self.step, desc=os.path.basename(c.out.rstrip("/")),
                   dynamic_ncols=True, mininterval=2.0)
        batches = self._batches()
        stopped_early = False
        samples, t_mark = 0, time.monotonic()
        while self.step < c.steps:
            idx = next(batches)
            for g in self.opt.param_groups:
                g["lr"] = self._lr()
            self.module.train()
            loss, info = self.step_fn(idx, self.gen)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.module.parameters(), 1.0)
            self.opt.step()
            self.ema.update(self.module)
            self.step += 1
            samples += len(idx)
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            rec = {"step": self.step, "loss": float(loss.item()), "lr": self._lr(), **info}
            last = self.step == c.steps
            if self.step % c.eval_every == 0 or last:
                rec["val_loss"] = float(self.val_fn(self.ema.module))
                now = time.monotonic()
                rec["samples_per_s"] = samples / max(1e-9, now - t_mark)
                samples, t_mark = 0, now
            self._log(rec)
            if self.step % c.checkpoint_every == 0 or last:
                self._save()
                plot_losses(self.log_path, os.path.join(c.out, "loss.png"))
            if c.time_budget_s is not None and time.monotonic() - start > c.time_budget_s:
                self._save()
                plot_losses(self.log_path, os.path.join(c.out, "loss.png"))
                stopped_early = True
                break
        bar.close()
        return {"step": self.step, "finished": self.step >= c.steps and not stopped_early}


def read_log(path: str) -> list[dict]:
    return [json.loads(ln) for ln in open(path) if ln.strip()]


def plot_losses(log_path: str, png: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_log(log_path)
    if not recs:
        return
    steps = np.array([r["step"] for r in recs])
    loss = np.array([r["loss"] for r in recs])
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    k = max(1, len(loss) // 100)
    smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
    ax.plot(steps, loss, alpha=0.25, color="C0", lw=0.7)
    ax.plot(steps[k - 1:], smooth, color="C0", label="train (batch)")
    val = [(r["step"], r["val_loss"]) for r in recs if "val_loss" in r]
    if val:
        ax.plot(*zip(*val), "o-", color="C1", label="validation (EMA)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = png + ".partial.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, png)
