"""Models (Flax NNX): graph attention, 3DFlowNet, 3DPickNet, and a factory from configs."""

from __future__ import annotations

from flax import nnx

from ffan_jax.models.ffn import FFNFlowNet, FFNPickNet
from ffan_jax.models.flownet import FlowNet3D
from ffan_jax.models.gat import GATEncoder, GATLayer
from ffan_jax.models.picknet import PickNet3D

__all__ = [
    "FFNFlowNet",
    "FFNPickNet",
    "FlowNet3D",
    "GATEncoder",
    "GATLayer",
    "PickNet3D",
    "create_model",
]

MODELS = ("flownet", "picknet1", "picknet2", "ffn_flownet", "ffn_picknet1", "ffn_picknet2")


def create_model(name: str, cfg: dict, *, seed: int = 0):
    """Build a model from its config section; raises ValueError on unknown names or fields."""
    rngs = nnx.Rngs(seed)
    cfg = dict(cfg)
    if name.startswith("ffn_"):  # the FabricFlowNet baseline (image models)
        unknown = set(cfg) - {"image_size", "width"}
        if unknown:
            raise ValueError(f"unknown model config fields {sorted(unknown)} for {name!r}")
        size = int(cfg.get("image_size", 64))
        if size % 32:
            raise ValueError(f"{name}: image_size must be a multiple of 32, got {size}")
        if name == "ffn_flownet":
            return FFNFlowNet(rngs=rngs)
        if name in ("ffn_picknet1", "ffn_picknet2"):
            return FFNPickNet(
                in_channels=2 if name == "ffn_picknet1" else 3,
                width=int(cfg.get("width", 32)),
                rngs=rngs,
            )
        raise ValueError(f"unknown model {name!r}; choose from {list(MODELS)}")
    allowed = {"width", "heads", "query_block", "transformer", "edge_features", "global_context"}
    unknown = set(cfg) - allowed
    if unknown:
        raise ValueError(f"unknown model config fields {sorted(unknown)} for {name!r}")
    if name == "flownet":
        if "global_context" in cfg:
            raise ValueError("flownet: 'global_context' is a PickNet field; FlowNet has none")
        return FlowNet3D(rngs=rngs, **cfg)
    if "transformer" in cfg:
        raise ValueError(f"{name}: 'transformer' is a FlowNet field; PickNet has none")
    cfg.pop("query_block", None)
    if name == "picknet1":
        return PickNet3D(in_features=6, rngs=rngs, **cfg)
    if name == "picknet2":
        return PickNet3D(in_features=7, rngs=rngs, **cfg)
    raise ValueError(f"unknown model {name!r}; choose from {list(MODELS)}")
