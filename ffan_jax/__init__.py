"""ffan_jax: FabricFlowAlignNet (FFAN) in JAX/Flax, with a MuJoCo flex-cloth simulator.

Sub-packages: `sim` (physics, primitive, camera), `data`, `models`, `align`, `train`, `eval`.
"""

import os as _os

# Offscreen rendering on CPU machines: EGL (Mesa llvmpipe). Set MUJOCO_GL=osmesa to fall back.
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
