"""The trained policy in PyTorch (`python/midmoe_ref`), cut where the Rust runtime cuts it.

The runtime does not run the policy as one call: each expert runs on its own thread on its
camera's frames and publishes its embedding; the policy thread takes the latest embedding
of each expert, replaces one older than 500 ms by zeros (a *masked* expert: the zeros still
get the expert's type embedding added, as in the Rust plan), and runs the trunks, encoder,
fusion and DDIM loop on its own, newer frames. `Policy.act` runs everything on one frame
set, so the peer calls the same modules in the runtime's split instead:

- `expert_embed(j, frame)`: expert j's `embed` output on its camera's frame;
- `chunk(frames, embeds, qpos, noise)`: `Policy.encode_all`'s observation side with those
  embeddings (None = masked), then `Policy.sample` from the given initial noise, then
  de-normalisation: what `PolicyHead::run_observation` + `sample_observed` compute.

Everything is f32 on the CPU with one thread (`torch.set_num_threads(1)`).
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from midmoe_ref.config import PolicyConfig, from_dict
from midmoe_ref.model import Policy, make_scheduler
from midmoe_ref.preprocess import preprocess

CONFIG_KEY = "midmoe.config"


def load_checkpoint(path: str | Path) -> tuple[PolicyConfig, dict[str, torch.Tensor]]:
    """The config (from the safetensors metadata `midmoe.config`) and the tensors."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata() or {})
    if CONFIG_KEY not in meta:
        raise ValueError(f"checkpoint {path}: no {CONFIG_KEY!r} in its metadata "
                         f"(keys: {sorted(meta)}); not a midmoe export")
    cfg = from_dict(tomllib.loads(meta[CONFIG_KEY]))
    return cfg, load_file(str(path))


def encode_with_embeds(policy: Policy, cam_inputs: Sequence[torch.Tensor],
                       embeds: Sequence[torch.Tensor | None], qpos_norm: torch.Tensor) -> torch.Tensor:
    """M from preprocessed camera inputs [1, 3, H, W], expert embeddings [d] (None: masked,
    zeros) and the normalised qpos [1, qdim]: `Policy.encode_all` with the embeddings given."""
    cfg = policy.cfg
    if len(embeds) != len(policy.experts):
        raise ValueError(f"{len(embeds)} expert embeddings given, the model has "
                         f"{len(policy.experts)} experts")
    tokens = [policy.proprio(qpos_norm)[:, None, :]]
    for i, (cam, x) in enumerate(zip(policy.cameras, cam_inputs)):
        seq = cam.trunk(x).flatten(2).transpose(1, 2)
        tokens.append(cam.input_proj(seq) + policy.token_pos_embed + policy.camera_embed[i])
    e = None
    if embeds:
        zeros = torch.zeros(cfg.d_model)
        rows = [(zeros if emb is None else emb.reshape(-1)) + policy.expert_type_embed[j]
                for j, emb in enumerate(embeds)]
        e = torch.stack(rows, dim=0)[None]                               # [1, k, d]
    if cfg.fusion == "early" and e is not None:
        tokens.append(e)
    memory = policy.encoder(torch.cat(tokens, dim=1))
    if e is None:
        return memory
    if cfg.fusion == "moe":
        return torch.cat([memory, policy.fusion.forward_all(e, memory)["f"]], dim=1)
    if cfg.fusion == "concat":
        return torch.cat([memory, e], dim=1)
    return memory


class PeerPolicy:
    """A checkpoint loaded into the reference model, ready for the runtime's calls."""

    def __init__(self, checkpoint: str | Path):
        torch.set_num_threads(1)
        self.cfg, tensors = load_checkpoint(checkpoint)
        self.model = Policy(self.cfg)
        self.model.load_state_dict(tensors, strict=True)
        self.model.eval()
        self.scheduler = make_scheduler(self.cfg)
        if self.cfg.diffusion.eta != 0.0:
            raise ValueError(f"checkpoint {checkpoint}: eta = {self.cfg.diffusion.eta}; the "
                             f"runtime samples with eta 0 (no step noise), so must the peer")
        self.chunk_len, self.action_dim = self.cfg.chunk, self.cfg.action_dim

    @property
    def n_experts(self) -> int:
        return len(self.cfg.experts)

    def expert_camera(self, j: int) -> int:
        return self.cfg.experts[j].camera

    @torch.inference_mode()
    def expert_embed(self, j: int, frame: np.ndarray) -> torch.Tensor:
        """Expert j's embedding [d] on its camera's uint8 HWC frame."""
        e = self.cfg.experts[j]
        x = preprocess(frame, e.height, e.width, self.cfg.mean, self.cfg.std)[None]
        return self.model.experts[j].forward_all(x)["embed"][0].clone()

    @torch.inference_mode()
    def chunk(self, frames: Sequence[np.ndarray], embeds: Sequence[torch.Tensor | None],
              qpos: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """One de-normalised chunk, flat row-major [chunk * action_dim] f32."""
        cfg = self.cfg
        if len(frames) != cfg.n_cameras:
            raise ValueError(f"{len(frames)} frames given, the model takes {cfg.n_cameras}")
        n = self.chunk_len * self.action_dim
        if noise.size != n:
            raise ValueError(f"{noise.size} noise values given, a chunk takes {n}")
        cams = [preprocess(f, cfg.height, cfg.width, cfg.mean, cfg.std)[None] for f in frames]
        q = torch.as_tensor(np.asarray(qpos, dtype=np.float32)).reshape(1, -1)
        q = self.model.normalization.qpos.normalise(q)
        m = encode_with_embeds(self.model, cams, embeds, q)
        noisy = torch.from_numpy(np.asarray(noise, dtype=np.float32).reshape(1, self.chunk_len,
                                                                              self.action_dim))
        x = self.model.sample(m, noisy, self.scheduler)
        return self.model.normalization.action.denormalise(x).reshape(-1).numpy().astype(np.float32)
