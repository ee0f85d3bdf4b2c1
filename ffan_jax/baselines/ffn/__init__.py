"""The FabricFlowNet (FFN) baseline, on top-down depth images of the same simulator.

- `raster`: depth images of the cloth mesh in JAX, on the simulator's top camera;
- `models`: FFN's FlowNet and PickNets (registered models "ffn_flownet", "ffn_picknet1",
  "ffn_picknet2");
- `train`: its train and validation steps (registered stages "ffn_flownet", "ffn_picknet");
- `policy`: its policy, the same signature as FFAN's (registered method "ffn");
- `bench`: `ffan bench ffn`, the rasteriser against MuJoCo's depth camera and the train step.

Importing this package registers all of it; `ffan` (the CLI) and `ffan_jax.paper` do.
"""

from ffan_jax.baselines.ffn import models, policy, train  # noqa: F401  (registers them)
from ffan_jax.baselines.ffn.policy import FFNPolicyConfig, load_ffn_policy, make_ffn_policy
from ffan_jax.baselines.ffn.raster import ImageCamera

__all__ = ["FFNPolicyConfig", "ImageCamera", "load_ffn_policy", "make_ffn_policy"]
