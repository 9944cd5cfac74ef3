"""PyTorch reference of the Mid-Level MoE policy (models/ARCHITECTURE.md).

state_dict names are the contract's names (and the safetensors names). Batched internally
(leading batch dim B) but the contract, the goldens and the Rust side use batch 1.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.models.resnet import BasicBlock, Bottleneck, conv1x1

from .config import ExpertConfig, PolicyConfig, TrunkConfig, KEYPOINTS_K, TRACE_P
from .preprocess import preprocess


# --------------------------------------------------------------------------------------
# ResNet trunk
# --------------------------------------------------------------------------------------
class ResNetTrunk(nn.Module):
    """torchvision ResNet without avgpool/fc, generalised by base_width/layers/block.

    Built from torchvision's own BasicBlock / Bottleneck / conv1x1, with torchvision's
    _make_layer logic, so every state-dict name equals torchvision's (conv1, bn1,
    layer1.0.conv1, ..., layerN.0.downsample.{0,1}). torchvision ties conv1's width and the
    layer widths to 64; here they are base_width * (1, 2, 4, 8). Bottleneck's inner width
    is `planes` (torchvision's width_per_group stays 64, groups 1), stride on the 3x3 (v1.5).
    With base_width 64 this is exactly resnet18/34/50 minus avgpool/fc (asserted in
    scripts/golden/make_goldens.py and test_ref.py).
    """

    def __init__(self, cfg: TrunkConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        block = BasicBlock if cfg.block == "basic" else Bottleneck
        w = cfg.base_width
        self.inplanes = w
        self.conv1 = nn.Conv2d(3, w, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(block, w, cfg.layers[0])
        self.layer2 = self._make_layer(block, 2 * w, cfg.layers[1], stride=2)
        self.layer3 = self._make_layer(block, 4 * w, cfg.layers[2], stride=2)
        self.layer4 = self._make_layer(block, 8 * w, cfg.layers[3], stride=2)
        self.out_channels = 8 * w * block.expansion

    def _make_layer(self, block, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                conv1x1(self.inplanes, planes * block.expansion, stride),
                nn.BatchNorm2d(planes * block.expansion),
            )
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        for _ in range(1, blocks):
            layers.append(block(self.inplanes, planes))
        return nn.Sequential(*layers)

    def forward_all(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {}
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out["stem"] = x
        for name in ("layer1", "layer2", "layer3", "layer4"):
            x = getattr(self, name)(x)
            out[name] = x
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_all(x)["layer4"]


# --------------------------------------------------------------------------------------
# Transformer pieces
# --------------------------------------------------------------------------------------
class Attention(nn.Module):
    """out_proj(concat_h softmax(Q_h K_h^T / sqrt(d/heads)) V_h); no masks, no dropout."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        assert d % heads == 0
        self.heads = heads
        self.q_proj = nn.Linear(d, d)
        self.k_proj = nn.Linear(d, d)
        self.v_proj = nn.Linear(d, d)
        self.out_proj = nn.Linear(d, d)

    def forward(self, xq: torch.Tensor, xkv: torch.Tensor) -> torch.Tensor:
        b, tq, d = xq.shape
        tk = xkv.shape[1]
        h, dh = self.heads, d // self.heads
        q = self.q_proj(xq).view(b, tq, h, dh).transpose(1, 2)   # [B, H, Tq, dh]
        k = self.k_proj(xkv).view(b, tk, h, dh).transpose(1, 2)  # [B, H, Tk, dh]
        v = self.v_proj(xkv).view(b, tk, h, dh).transpose(1, 2)
        scores = torch.matmul(q, k.transpose(-2, -1)) / math.sqrt(dh)
        attn = torch.softmax(scores, dim=-1)
        o = torch.matmul(attn, v).transpose(1, 2).reshape(b, tq, d)
        return self.out_proj(o)


class FFN(nn.Module):
    def __init__(self, d: int, ffn: int):
        super().__init__()
        self.fc1 = nn.Linear(d, ffn)
        self.fc2 = nn.Linear(ffn, d)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))  # exact (erf) GELU


class MLP2(nn.Module):
    """fc1 -> GELU -> fc2 (proprio, time_mlp)."""

    def __init__(self, d_in: int, d: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d)
        self.fc2 = nn.Linear(d, d)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class EncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-5)
        self.self_attn = Attention(d, heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-5)
        self.ffn = FFN(d, ffn)

    def forward(self, x):
        h = self.norm1(x)
        x = x + self.self_attn(h, h)
        x = x + self.ffn(self.norm2(x))
        return x


class Encoder(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int, n_layers: int):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(d, heads, ffn) for _ in range(n_layers))
        self.norm = nn.LayerNorm(d, eps=1e-5)

    def forward(self, x):
        for layer in self.layers:
            x = layer(x)
        return self.norm(x)


class MoEFusion(nn.Module):
    """z = E + self_attn(norm1(E)); f = z + cross_attn(norm2(z), memory)."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-5)
        self.self_attn = Attention(d, heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-5)
        self.cross_attn = Attention(d, heads)

    def forward_all(self, e: torch.Tensor, memory: torch.Tensor) -> dict[str, torch.Tensor]:
        h = self.norm1(e)
        z = e + self.self_attn(h, h)
        f = z + self.cross_attn(self.norm2(z), memory)
        return {"z": z, "f": f}

    def forward(self, e, memory):
        return self.forward_all(e, memory)["f"]


class DecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-5)
        self.self_attn = Attention(d, heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-5)
        self.cross_attn = Attention(d, heads)
        self.norm3 = nn.LayerNorm(d, eps=1e-5)
        self.ffn = FFN(d, ffn)

    def forward(self, x, m):
        h = self.norm1(x)
        x = x + self.self_attn(h, h)
        x = x + self.cross_attn(self.norm2(x), m)
        x = x + self.ffn(self.norm3(x))
        return x


def timestep_sinusoid(t: torch.Tensor, d: int) -> torch.Tensor:
    """[B] timesteps (f32) -> [B, d] = concat(sin(t f_i), cos(t f_i)),
    f_i = exp(-ln(10000) * i / (d/2)), i = 0 .. d/2-1, all in f32."""
    half = d // 2
    i = torch.arange(half, dtype=torch.float32)
    freqs = torch.exp(-math.log(10000.0) * i / half)
    args = t.to(torch.float32)[:, None] * freqs[None, :]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class Decoder(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int, n_layers: int, chunk: int,
                 action_dim: int):
        super().__init__()
        self.d = d
        self.time_mlp = MLP2(d, d)
        self.action_in = nn.Linear(action_dim, d)
        self.action_pos_embed = nn.Parameter(torch.zeros(chunk, d))
        self.layers = nn.ModuleList(DecoderLayer(d, heads, ffn) for _ in range(n_layers))
        self.norm = nn.LayerNorm(d, eps=1e-5)
        self.action_out = nn.Linear(d, action_dim)

    def forward_all(self, noisy: torch.Tensor, t: torch.Tensor, m: torch.Tensor):
        """noisy [B, T, 14], t [B] (integer timesteps, any dtype), m [B, S, d]."""
        sin = timestep_sinusoid(t, self.d)
        temb = self.time_mlp(sin)                                   # [B, d]
        x = self.action_in(noisy) + self.action_pos_embed + temb[:, None, :]
        for layer in self.layers:
            x = layer(x, m)
        out = self.action_out(self.norm(x))
        return {"sinusoid": sin, "temb": temb, "x_in": x, "out": out}

    def forward(self, noisy, t, m):
        return self.forward_all(noisy, t, m)["out"]


# --------------------------------------------------------------------------------------
# Observation side
# --------------------------------------------------------------------------------------
class CameraEncoder(nn.Module):
    def __init__(self, trunk_cfg: TrunkConfig, d: int):
        super().__init__()
        self.trunk = ResNetTrunk(trunk_cfg)
        self.input_proj = nn.Linear(self.trunk.out_channels, d)


class Expert(nn.Module):
    def __init__(self, cfg: ExpertConfig, d: int):
        super().__init__()
        self.cfg = cfg
        self.trunk = ResNetTrunk(cfg.trunk)
        c = self.trunk.out_channels
        self.head = nn.Linear(c, cfg.out_dim)
        self.embed = nn.Linear(c, d)

    def forward_all(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        feat = self.trunk(x)                      # [B, C, h, w]
        pooled = feat.mean(dim=(2, 3))            # global average pool -> [B, C]
        raw = self.head(pooled)
        return {"feature": feat, "pooled": pooled, "head": raw,
                "decoded": decode_head(self.cfg.kind, raw), "embed": self.embed(pooled)}


def decode_head(kind: str, raw: torch.Tensor) -> torch.Tensor:
    """Decode a raw head output [B, out_dim] (ARCHITECTURE.md table). Layouts are
    interleaved per item: keypoints/trace2d -> [B, n, 2] (u, v); trace_pose -> [B, P, 6]
    (u, v, qw, qx, qy, qz); trace_depth -> [B, P, 3] (u, v, depth); bbox3d -> [B, 7]
    (cx, cy, cz, sx, sy, sz, yaw); grasp -> [B, 10] (centroid xyz, approach xyz, q wxyz)."""
    b = raw.shape[0]
    if kind == "bbox2d":
        return torch.sigmoid(raw)
    if kind == "bbox3d":
        return torch.cat([raw[:, 0:3], F.softplus(raw[:, 3:6]), raw[:, 6:7]], dim=1)
    if kind == "grasp":
        return torch.cat([raw[:, 0:6], F.normalize(raw[:, 6:10], dim=1)], dim=1)
    if kind == "keypoints":
        return torch.sigmoid(raw).view(b, KEYPOINTS_K, 2)
    if kind == "trace2d":
        return torch.sigmoid(raw).view(b, TRACE_P, 2)
    if kind == "trace_pose":
        r = raw.view(b, TRACE_P, 6)
        return torch.cat([torch.sigmoid(r[..., 0:2]), F.normalize(r[..., 2:6], dim=-1)], dim=-1)
    if kind == "trace_depth":
        r = raw.view(b, TRACE_P, 3)
        return torch.cat([torch.sigmoid(r[..., 0:2]), r[..., 2:3]], dim=-1)
    if kind == "language":
        return raw
    raise ValueError(f"unknown expert kind {kind!r}")


# --------------------------------------------------------------------------------------
# Normalisation (what a checkpoint's training set measured; identity when untrained)
# --------------------------------------------------------------------------------------
class Affine(nn.Module):
    """x_normalised = (x - offset) / scale, per dimension; buffers, saved with the weights."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("offset", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset) / self.scale

    def denormalise(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset


class Normalization(nn.Module):
    """Joint positions in, actions out: the network sees and predicts normalised values;
    midmoe applies the same two transforms (models::normalization)."""

    def __init__(self, qpos_dim: int, action_dim: int):
        super().__init__()
        self.qpos = Affine(qpos_dim)
        self.action = Affine(action_dim)


# --------------------------------------------------------------------------------------
# The policy
# --------------------------------------------------------------------------------------
class Policy(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        d = cfg.d_model
        n_tok = cfg.tokens_per_camera
        self.cameras = nn.ModuleList(CameraEncoder(cfg.camera_trunk, d)
                                     for _ in range(cfg.n_cameras))
        self.token_pos_embed = nn.Parameter(torch.zeros(n_tok, d))
        self.camera_embed = nn.Parameter(torch.zeros(cfg.n_cameras, d))
        self.proprio = MLP2(cfg.qpos_dim, d)
        self.experts = nn.ModuleList(Expert(e, d) for e in cfg.experts)
        # No experts (the plain diffusion-policy baseline): no expert tokens, M = memory.
        if cfg.experts:
            self.expert_type_embed = nn.Parameter(torch.zeros(len(cfg.experts), d))
        self.encoder = Encoder(d, cfg.heads, cfg.ffn, cfg.encoder_layers)
        if cfg.fusion == "moe" and cfg.experts:
            self.fusion = MoEFusion(d, cfg.heads)
        self.normalization = Normalization(cfg.qpos_dim, cfg.action_dim)
        self.decoder = Decoder(d, cfg.heads, cfg.ffn, cfg.decoder_layers, cfg.chunk,
                               cfg.action_dim)

    # -- observation -> M ---------------------------------------------------------------
    def preprocess_frames(self, frames: Sequence[Any]) -> dict[str, list[torch.Tensor]]:
        cfg = self.cfg
        if len(frames) != cfg.n_cameras:
            raise ValueError(f"expected {cfg.n_cameras} frames, got {len(frames)}")
        cams = [preprocess(f, cfg.height, cfg.width, cfg.mean, cfg.std) for f in frames]
        exps = [preprocess(frames[e.camera], e.height, e.width, cfg.mean, cfg.std)
                for e in cfg.experts]
        return {"cameras": cams, "experts": exps}

    def encode_all(self, cam_inputs: Sequence[torch.Tensor], expert_inputs: Sequence[torch.Tensor],
                   qpos: torch.Tensor, expert_pooled: Sequence[torch.Tensor] | None = None
                   ) -> dict[str, Any]:
        """cam_inputs / expert_inputs: preprocessed [B, 3, H, W]; qpos [B, 14] (normalised).
        `expert_pooled` ([B, C] per expert, instead of `expert_inputs`): frozen experts'
        pooled features computed once (training), so only their `embed` runs here."""
        cfg = self.cfg
        out: dict[str, Any] = {"cam_feature": [], "cam_tokens": [], "expert": []}
        tokens = [self.proprio(qpos)[:, None, :]]                    # [B, 1, d]
        out["proprio_token"] = tokens[0][:, 0]
        for i, (cam, x) in enumerate(zip(self.cameras, cam_inputs)):
            feat = cam.trunk(x)                                       # [B, C, h, w]
            seq = feat.flatten(2).transpose(1, 2)                     # [B, h*w, C], (y, x)
            tok = cam.input_proj(seq) + self.token_pos_embed + self.camera_embed[i]
            out["cam_feature"].append(feat)
            out["cam_tokens"].append(tok)
            tokens.append(tok)
        e_tokens = []
        for j, expert in enumerate(self.experts):
            if expert_pooled is None:
                r = expert.forward_all(expert_inputs[j])
            else:
                r = {"embed": expert.embed(expert_pooled[j])}
            out["expert"].append(r)
            e_tokens.append(r["embed"] + self.expert_type_embed[j])
        e = torch.stack(e_tokens, dim=1) if e_tokens else None         # [B, k, d]
        out["expert_tokens"] = e
        if cfg.fusion == "early" and e is not None:
            tokens.append(e)
        x = torch.cat(tokens, dim=1)
        out["encoder_input"] = x
        memory = self.encoder(x)
        out["memory"] = memory
        if e is None:
            m = memory
        elif cfg.fusion == "moe":
            fz = self.fusion.forward_all(e, memory)
            out["fusion_z"], out["fusion_f"] = fz["z"], fz["f"]
            m = torch.cat([memory, fz["f"]], dim=1)
        elif cfg.fusion == "concat":
            m = torch.cat([memory, e], dim=1)
        else:
            m = memory
        out["M"] = m
        return out

    def encode_frames(self, frames: Sequence[Any], qpos) -> dict[str, Any]:
        """uint8 HWC frames (one per camera) + measured qpos [14] (normalised here) ->
        everything, batch 1."""
        pre = self.preprocess_frames(frames)
        qpos = torch.as_tensor(qpos, dtype=torch.float32).reshape(1, -1)
        qpos = self.normalization.qpos.normalise(qpos)
        out = self.encode_all([x[None] for x in pre["cameras"]],
                              [x[None] for x in pre["experts"]], qpos)
        out["cam_pre"] = pre["cameras"]
        out["expert_pre"] = pre["experts"]
        return out

    # -- denoiser -------------------------------------------------------------------------
    def denoise(self, m: torch.Tensor, noisy: torch.Tensor, t) -> torch.Tensor:
        t = torch.as_tensor(t).reshape(-1).to(torch.float32).expand(noisy.shape[0])
        return self.decoder(noisy, t, m)

    def sample(self, m: torch.Tensor, noisy: torch.Tensor, scheduler, record=None) -> torch.Tensor:
        """A diffusers-scheduler denoising loop from `noisy` (already at the first timestep;
        DDIM's init_noise_sigma is 1). `record`, if a list, gets (t, model_output, sample)."""
        x = noisy
        for t in scheduler.timesteps:
            eps = self.denoise(m, x, int(t))
            x = scheduler.step(eps, t, x, eta=self.cfg.diffusion.eta).prev_sample
            if record is not None:
                record.append((int(t), eps, x))
        return x

    def act(self, frames: Sequence[Any], qpos, noisy: torch.Tensor, scheduler) -> torch.Tensor:
        """Frames + measured qpos -> one chunk of actions in joint units (de-normalised),
        from the initial noise `noisy` [1, chunk, action_dim]: what midmoe computes."""
        m = self.encode_frames(frames, qpos)["M"]
        return self.normalization.action.denormalise(self.sample(m, noisy, scheduler))


def make_scheduler(cfg: PolicyConfig):
    """diffusers' DDIMScheduler as the config says, with set_timesteps already called."""
    from diffusers import DDIMScheduler

    dc = cfg.diffusion
    s = DDIMScheduler(num_train_timesteps=dc.train_steps, beta_start=dc.beta_start,
                      beta_end=dc.beta_end, beta_schedule=dc.beta_schedule,
                      clip_sample=dc.clip_sample, clip_sample_range=dc.clip_sample_range,
                      set_alpha_to_one=dc.set_alpha_to_one, steps_offset=dc.steps_offset,
                      prediction_type=dc.prediction_type,
                      timestep_spacing=dc.timestep_spacing)
    s.set_timesteps(dc.inference_steps)
    return s
