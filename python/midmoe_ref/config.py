"""Policy configuration (models/ARCHITECTURE.md, "Configs").

`tiny()` is the test config. `load_toml(path)` reads a TOML file with this layout (every key
optional, defaults = tiny):

    fusion = "moe"                 # "moe" | "concat" | "early"
    [cameras]
    count = 4
    height = 64
    width = 64
    [cameras.trunk]
    block = "basic"                # "basic" | "bottleneck"
    layers = [1, 1, 1, 1]
    base_width = 4
    [[experts]]                    # one table per expert, in order j = 0, 1, ...
    kind = "bbox2d"
    camera = 0
    height = 64
    width = 64
    trunk = { block = "basic", layers = [1, 1, 1, 1], base_width = 4 }
    [transformer]
    d_model = 32
    heads = 4
    ffn = 64
    encoder_layers = 2
    decoder_layers = 2
    [action]
    chunk = 10
    dim = 14                       # default: the rig's joint vector (rig/aloha-sim.toml)
    qpos_dim = 14
    [preprocess]
    mean = [0.485, 0.456, 0.406]
    std = [0.229, 0.224, 0.225]
    [diffusion]                    # diffusers DDIMScheduler arguments
    train_steps = 50
    inference_steps = 5
    beta_start = 0.0001
    beta_end = 0.02
    beta_schedule = "linear"
    prediction_type = "epsilon"
    clip_sample = false
    clip_sample_range = 1.0
    set_alpha_to_one = true
    steps_offset = 0
    timestep_spacing = "leading"
    eta = 0.0
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import midmoe_rig

#: The policy's action and qpos width by default: the simulated rig's joint vector.
JOINT_VECTOR_WIDTH = midmoe_rig.load(midmoe_rig.ALOHA_SIM).joint_vector_width

# out_dim per expert kind (ARCHITECTURE.md table); K keypoints = 8, P trace points = 10.
KEYPOINTS_K = 8
TRACE_P = 10
OUT_DIM = {
    "bbox2d": 4,
    "bbox3d": 7,
    "grasp": 10,
    "keypoints": 2 * KEYPOINTS_K,
    "trace2d": 2 * TRACE_P,
    "trace_pose": 6 * TRACE_P,
    "trace_depth": 3 * TRACE_P,
    "language": 4,
}
FUSIONS = ("moe", "concat", "early")


@dataclass
class TrunkConfig:
    block: str = "basic"  # "basic" (expansion 1) or "bottleneck" (expansion 4)
    layers: list[int] = field(default_factory=lambda: [1, 1, 1, 1])
    base_width: int = 4

    @property
    def expansion(self) -> int:
        return 1 if self.block == "basic" else 4

    @property
    def out_channels(self) -> int:
        return 8 * self.base_width * self.expansion

    def validate(self) -> None:
        if self.block not in ("basic", "bottleneck"):
            raise ValueError(f"unknown block {self.block!r}")
        if len(self.layers) != 4 or any(n < 1 for n in self.layers):
            raise ValueError(f"layers must be 4 positive counts, got {self.layers}")
        if self.base_width < 1:
            raise ValueError("base_width must be >= 1")


@dataclass
class ExpertConfig:
    kind: str = "bbox2d"
    camera: int = 0
    height: int = 64
    width: int = 64
    trunk: TrunkConfig = field(default_factory=TrunkConfig)

    @property
    def out_dim(self) -> int:
        return OUT_DIM[self.kind]


@dataclass
class DiffusionConfig:
    train_steps: int = 50
    inference_steps: int = 5
    beta_start: float = 0.0001
    beta_end: float = 0.02
    beta_schedule: str = "linear"
    prediction_type: str = "epsilon"
    clip_sample: bool = False
    clip_sample_range: float = 1.0
    set_alpha_to_one: bool = True
    steps_offset: int = 0
    timestep_spacing: str = "leading"
    eta: float = 0.0


@dataclass
class PolicyConfig:
    name: str = "tiny"
    n_cameras: int = 4
    height: int = 64
    width: int = 64
    camera_trunk: TrunkConfig = field(default_factory=TrunkConfig)
    experts: list[ExpertConfig] = field(default_factory=lambda: [
        ExpertConfig(kind="bbox2d"), ExpertConfig(kind="trace2d")])
    d_model: int = 32
    heads: int = 4
    ffn: int = 64
    encoder_layers: int = 2
    decoder_layers: int = 2
    chunk: int = 10
    action_dim: int = JOINT_VECTOR_WIDTH
    qpos_dim: int = JOINT_VECTOR_WIDTH
    fusion: str = "moe"
    mean: list[float] = field(default_factory=lambda: [0.485, 0.456, 0.406])
    std: list[float] = field(default_factory=lambda: [0.229, 0.224, 0.225])
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    @property
    def tokens_per_camera(self) -> int:
        h, w = self.feature_hw
        return h * w

    @property
    def feature_hw(self) -> tuple[int, int]:
        return trunk_output_hw(self.height, self.width)

    def validate(self) -> None:
        self.camera_trunk.validate()
        if self.fusion not in FUSIONS:
            raise ValueError(f"unknown fusion {self.fusion!r}")
        if self.d_model % self.heads or self.d_model % 2:
            raise ValueError("d_model must be even and divisible by heads")
        for e in self.experts:
            e.trunk.validate()
            if e.kind not in OUT_DIM:
                raise ValueError(f"unknown expert kind {e.kind!r}")
            if not 0 <= e.camera < self.n_cameras:
                raise ValueError(f"expert camera {e.camera} out of range")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _conv_out(n: int, k: int, s: int, p: int) -> int:
    return (n + 2 * p - k) // s + 1


def trunk_output_hw(h: int, w: int) -> tuple[int, int]:
    """Spatial size of a trunk's layer4 output (conv1 7/2 p3, maxpool 3/2 p1, 3 stride-2
    3x3 p1 convs): exactly H/32 x W/32 when H, W are multiples of 32."""
    for k, s, p in ((7, 2, 3), (3, 2, 1), (3, 2, 1), (3, 2, 1), (3, 2, 1)):
        h, w = _conv_out(h, k, s, p), _conv_out(w, k, s, p)
    return h, w


def tiny() -> PolicyConfig:
    cfg = PolicyConfig()
    cfg.validate()
    return cfg


def _trunk_from(d: dict[str, Any] | None, default: TrunkConfig) -> TrunkConfig:
    d = d or {}
    return TrunkConfig(block=d.get("block", default.block),
                       layers=list(d.get("layers", default.layers)),
                       base_width=int(d.get("base_width", default.base_width)))


def _diffusion_from(d: dict[str, Any]) -> DiffusionConfig:
    """`[diffusion]` in either layout: this module's flat one, or the Rust configs'
    (models/configs/*.toml: `inference_steps` plus diffusers' own argument names under
    `[diffusion.scheduler]`). Arguments the reference does not model keep diffusers'
    defaults on both sides and are refused here when set otherwise."""
    if "scheduler" not in d:
        return DiffusionConfig(**{**dataclasses.asdict(DiffusionConfig()), **d})
    sch = dict(d["scheduler"])
    # diffusers' DDIMScheduler defaults, which the Rust DdimConfig shares.
    out = dict(train_steps=int(sch.pop("num_train_timesteps", 1000)),
               inference_steps=int(d.get("inference_steps", DiffusionConfig.inference_steps)),
               beta_start=float(sch.pop("beta_start", 0.0001)),
               beta_end=float(sch.pop("beta_end", 0.02)),
               beta_schedule=sch.pop("beta_schedule", "linear"),
               prediction_type=sch.pop("prediction_type", "epsilon"),
               clip_sample=bool(sch.pop("clip_sample", True)),
               clip_sample_range=float(sch.pop("clip_sample_range", 1.0)),
               set_alpha_to_one=bool(sch.pop("set_alpha_to_one", True)),
               steps_offset=int(sch.pop("steps_offset", 0)),
               timestep_spacing=sch.pop("timestep_spacing", "leading"),
               eta=float(d.get("eta", 0.0)))
    unmodelled = {k: v for k, v in sch.items()
                  if (k, v) not in (("thresholding", False), ("rescale_betas_zero_snr", False))}
    if unmodelled:
        raise ValueError(f"diffusion.scheduler: arguments the reference does not model: "
                         f"{sorted(unmodelled)}")
    return DiffusionConfig(**out)


def from_dict(d: dict[str, Any]) -> PolicyConfig:
    """A config from this module's TOML layout or the Rust configs' (models/configs/*.toml:
    the camera trunk under `[trunk]`, mean/std under `[cameras]`, `[diffusion.scheduler]`,
    `int8` flags, which only the Rust side uses)."""
    base = PolicyConfig()
    cams = d.get("cameras", {})
    tr = d.get("transformer", {})
    act = d.get("action", {})
    pre = d.get("preprocess", {}) or {k: cams[k] for k in ("mean", "std") if k in cams}
    camera_trunk = _trunk_from(cams.get("trunk", d.get("trunk")), base.camera_trunk)
    if "experts" in d:
        experts = [ExpertConfig(kind=e["kind"], camera=int(e.get("camera", 0)),
                                height=int(e.get("height", cams.get("height", base.height))),
                                width=int(e.get("width", cams.get("width", base.width))),
                                trunk=_trunk_from(e.get("trunk"), camera_trunk))
                   for e in d["experts"]]
    else:
        experts = base.experts
    diff = _diffusion_from(d.get("diffusion", {}))
    cfg = PolicyConfig(
        name=d.get("name", base.name),
        n_cameras=int(cams.get("count", base.n_cameras)),
        height=int(cams.get("height", base.height)),
        width=int(cams.get("width", base.width)),
        camera_trunk=camera_trunk,
        experts=experts,
        d_model=int(tr.get("d_model", base.d_model)),
        heads=int(tr.get("heads", base.heads)),
        ffn=int(tr.get("ffn", base.ffn)),
        encoder_layers=int(tr.get("encoder_layers", base.encoder_layers)),
        decoder_layers=int(tr.get("decoder_layers", base.decoder_layers)),
        chunk=int(act.get("chunk", base.chunk)),
        action_dim=int(act.get("dim", base.action_dim)),
        qpos_dim=int(act.get("qpos_dim", base.qpos_dim)),
        fusion=d.get("fusion", base.fusion),
        mean=list(pre.get("mean", base.mean)),
        std=list(pre.get("std", base.std)),
        diffusion=diff,
    )
    cfg.validate()
    return cfg


def load_toml(path: str) -> PolicyConfig:
    import tomllib

    with open(path, "rb") as f:
        return from_dict(tomllib.load(f))


def to_toml(cfg: PolicyConfig) -> str:
    """The TOML text that `load_toml` reads back to `cfg`."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    def trunk(t: TrunkConfig) -> str:
        return f'{{ block = "{t.block}", layers = {val(t.layers)}, base_width = {t.base_width} }}'

    lines = [f'name = "{cfg.name}"', f'fusion = "{cfg.fusion}"', "", "[cameras]",
             f"count = {cfg.n_cameras}", f"height = {cfg.height}", f"width = {cfg.width}",
             f"trunk = {trunk(cfg.camera_trunk)}", ""]
    for e in cfg.experts:
        lines += ["[[experts]]", f'kind = "{e.kind}"', f"camera = {e.camera}",
                  f"height = {e.height}", f"width = {e.width}", f"trunk = {trunk(e.trunk)}", ""]
    lines += ["[transformer]", f"d_model = {cfg.d_model}", f"heads = {cfg.heads}",
              f"ffn = {cfg.ffn}", f"encoder_layers = {cfg.encoder_layers}",
              f"decoder_layers = {cfg.decoder_layers}", "", "[action]",
              f"chunk = {cfg.chunk}", f"dim = {cfg.action_dim}", f"qpos_dim = {cfg.qpos_dim}",
              "", "[preprocess]", f"mean = {val(cfg.mean)}", f"std = {val(cfg.std)}", "",
              "[diffusion]"]
    for k, v in dataclasses.asdict(cfg.diffusion).items():
        lines.append(f"{k} = {val(v)}")
    return "\n".join(lines) + "\n"
