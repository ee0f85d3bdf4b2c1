"""Baselines the paper compares FFAN with, each a package that plugs into the core through its
registries (`ffan_jax.models.MODELS`, `ffan_jax.checkpoints.STAGES` and `METHODS`,
`ffan_jax.train.stages.STEPS`) and is not imported by it.

- `ffn`: FabricFlowNet (Weng et al., CoRL 2021), on top-down depth images.
"""
