"""Models (Flax NNX): graph attention, 3DFlowNet, 3DPickNet, and a factory from configs."""

from __future__ import annotations

from flax import nnx

from ffan_jax.models.flownet import FlowNet3D
from ffan_jax.models.gat import GATEncoder, GATLayer
from ffan_jax.models.picknet import PickNet3D

__all__ = ["FlowNet3D", "GATEncoder", "GATLayer", "PickNet3D", "create_model"]

MODELS = ("flownet", "picknet1", "picknet2")


def create_model(name: str, cfg: dict, *, seed: int = 0):
    """Build a model from its config section; raises ValueError on unknown names or fields."""
    rngs = nnx.Rngs(seed)
    cfg = dict(cfg)
    allowed = {"width", "heads", "query_block"}
    unknown = set(cfg) - allowed
    if unknown:
        raise ValueError(f"unknown model config fields {sorted(unknown)} for {name!r}")
    if name == "flownet":
        return FlowNet3D(rngs=rngs, **cfg)
    cfg.pop("query_block", None)
    if name == "picknet1":
        return PickNet3D(in_features=6, rngs=rngs, **cfg)
    if name == "picknet2":
        return PickNet3D(in_features=7, rngs=rngs, **cfg)
    raise ValueError(f"unknown model {name!r}; choose from {list(MODELS)}")
