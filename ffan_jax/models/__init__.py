"""Models (Flax NNX): graph attention, 3DFlowNet, 3DPickNet, and a registry that builds a model
from its name and config section.

`create_model(name, cfg)` looks the name up in `MODELS`. FFAN's models are registered here;
another package adds its own with `register_model` (the FFN baseline's image models register on
`import ffan_jax.baselines.ffn`).
"""

from __future__ import annotations

from collections.abc import Callable

from flax import nnx

from ffan_jax.errors import InputError
from ffan_jax.models.flownet import FlowNet3D
from ffan_jax.models.gat import GATEncoder, GATLayer
from ffan_jax.models.picknet import PickNet3D

__all__ = [
    "MODELS",
    "FlowNet3D",
    "GATEncoder",
    "GATLayer",
    "PickNet3D",
    "create_model",
    "register_model",
]

# name -> build(cfg: dict, rngs: nnx.Rngs) -> nnx.Module; it raises ValueError on a bad config.
MODELS: dict[str, Callable[[dict, nnx.Rngs], nnx.Module]] = {}


def register_model(name: str, build: Callable[[dict, nnx.Rngs], nnx.Module]) -> None:
    """Add a model to `MODELS` (registering a name twice is an error)."""
    if name in MODELS and MODELS[name] is not build:
        raise InputError(f"model {name!r} is already registered")
    MODELS[name] = build


def create_model(name: str, cfg: dict, *, seed: int = 0):
    """Build a model from its config section; raises ValueError on unknown names or fields."""
    if name not in MODELS:
        hint = " (the FFN baseline's register on `import ffan_jax.baselines.ffn`)"
        raise InputError(f"unknown model {name!r}; choose from {sorted(MODELS)}{hint}")
    return MODELS[name](dict(cfg), nnx.Rngs(seed))


_GRAPH_FIELDS = {
    "width",
    "heads",
    "query_block",
    "transformer",
    "edge_features",
    "global_context",
    "refine_neighbours",
    "cross_blocks",
}


def _checked(name: str, cfg: dict) -> dict:
    unknown = set(cfg) - _GRAPH_FIELDS
    if unknown:
        raise InputError(f"unknown model config fields {sorted(unknown)} for {name!r}")
    return cfg


def _flownet(cfg: dict, rngs: nnx.Rngs) -> FlowNet3D:
    cfg = _checked("flownet", cfg)
    if "global_context" in cfg:
        raise InputError("flownet: 'global_context' is a PickNet field; FlowNet has none")
    return FlowNet3D(rngs=rngs, **cfg)


def _picknet(name: str, in_features: int) -> Callable[[dict, nnx.Rngs], PickNet3D]:
    def build(cfg: dict, rngs: nnx.Rngs) -> PickNet3D:
        cfg = _checked(name, cfg)
        for field in ("transformer", "refine_neighbours", "cross_blocks"):
            if field in cfg:
                raise InputError(f"{name}: {field!r} is a FlowNet field; PickNet has none")
        cfg.pop("query_block", None)
        return PickNet3D(in_features=in_features, rngs=rngs, **cfg)

    return build


register_model("flownet", _flownet)
register_model("picknet1", _picknet("picknet1", 6))
register_model("picknet2", _picknet("picknet2", 7))
