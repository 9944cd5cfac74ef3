"""midmoe_ref: the PyTorch reference of the Mid-Level MoE policy (models/ARCHITECTURE.md).

The config and the deterministic-init formula need only numpy; the model needs torch and
is imported on first use of its names, so `midmoe_ref.config` and `midmoe_ref.init` (and
their tests, test_ref_numpy.py) work without torch. The preprocessing (torch) is
`midmoe_ref.preprocess.preprocess`: `midmoe_ref.preprocess` is its module.
"""
from .config import PolicyConfig, TrunkConfig, ExpertConfig, DiffusionConfig, tiny, load_toml
from .init import init_module, make_tensor, fnv1a64, splitmix64_values

_NEEDS_TORCH = {"Policy": "model", "ResNetTrunk": "model", "Attention": "model",
                "decode_head": "model", "make_scheduler": "model"}

__all__ = ["PolicyConfig", "TrunkConfig", "ExpertConfig", "DiffusionConfig", "tiny",
           "load_toml", "Policy", "ResNetTrunk", "Attention", "decode_head", "make_scheduler",
           "init_module", "make_tensor", "fnv1a64", "splitmix64_values"]


def __getattr__(name: str):
    if name in _NEEDS_TORCH:
        import importlib

        value = getattr(importlib.import_module(f"{__name__}.{_NEEDS_TORCH[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
