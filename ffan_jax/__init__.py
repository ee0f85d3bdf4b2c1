"""ffan_jax: FabricFlowAlignNet (FFAN) in JAX/Flax, with a MuJoCo flex-cloth simulator.

The package in layers, each importing only those below it (docs/architecture.md; `make lint`
checks it):

- `errors`, `geometry`, `cache`, `config`: error types, grid and point-cloud geometry, the
  FFAN_HOME cache and its config hash, experiment configs;
- `sim`: the cloth simulator, its pick-and-place primitive, camera and worker pool;
- `data`: fold datasets, procedural folds, goal sets, the stability sweep;
- `models`, `align`: the networks (Flax NNX), RANSAC and shape registration;
- `policy`: the FFAN policy (jit- and vmap-safe);
- `checkpoints`: runs and bundles on disk, `load_policy`, `load_trained`;
- `train`: training stages and runs;
- `eval`: metrics, closed-loop evaluation, its reports and benchmarks;
- `baselines`: FabricFlowNet, plugged in through the registries;
- `paper`, `cli`: the paper's experiments and the `ffan` command.
"""

import os as _os

# Offscreen rendering on CPU machines: EGL (Mesa llvmpipe). Set MUJOCO_GL=osmesa to fall back.
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
