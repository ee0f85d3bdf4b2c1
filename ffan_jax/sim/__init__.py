"""MuJoCo flex-cloth simulation: the cloth, the pick-and-place primitive, the camera, the flat
cloth and scripted folds (`folds`), a pool of simulator worker processes (`pool`), pictures of
a fold (`render`) and the simulator benchmark (`bench`)."""

from ffan_jax.sim.cloth import (
    LEGACY_OVERRIDES,
    STABILITY_OVERRIDES,
    ActionResult,
    Camera,
    ClothConfig,
    ClothSim,
    SimulationDiverged,
    build_mjcf,
    simulator_record,
)
from ffan_jax.sim.folds import (
    corner_indices,
    diagonal_fold_action,
    flat_cloth,
    flat_cloth_edges,
    flat_mesh,
    half_fold_action,
)

__all__ = [
    "LEGACY_OVERRIDES",
    "STABILITY_OVERRIDES",
    "ActionResult",
    "Camera",
    "ClothConfig",
    "ClothSim",
    "SimulationDiverged",
    "build_mjcf",
    "corner_indices",
    "diagonal_fold_action",
    "flat_cloth",
    "flat_cloth_edges",
    "flat_mesh",
    "half_fold_action",
    "simulator_record",
]
