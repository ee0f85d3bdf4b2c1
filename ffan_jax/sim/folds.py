"""The flat cloth and scripted reference folds on the square grid, as vertex-index actions.

Vertex k = i * grid + j sits at x = -side/2 + i * spacing, y = -side/2 + j * spacing.
"""

from __future__ import annotations

import numpy as np

from ffan_jax.geometry import corner_ids
from ffan_jax.sim.cloth import ClothConfig, ClothSim


def corner_indices(grid: int) -> dict[str, int]:
    """Corner vertex indices by name: x- / x+ and y- / y+."""
    return dict(zip(("x-y-", "x-y+", "x+y-", "x+y+"), map(int, corner_ids(grid)), strict=True))


def half_fold_action(grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Fold the x- half onto the x+ half: the two x- corners go onto the two x+ corners."""
    c = corner_indices(grid)
    return np.array([c["x-y-"], c["x-y+"]]), np.array([c["x+y-"], c["x+y+"]])


def diagonal_fold_action(grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Single-arm triangle fold: corner x-y- onto the opposite corner x+y+."""
    c = corner_indices(grid)
    return np.array([c["x-y-"], -1]), np.array([c["x+y+"], -1])


def flat_mesh(grid: int) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's flat grid x grid cloth: positions (N, 3), the start of every procedural
    fold, and mesh edges (E, 2)."""
    sim = ClothSim(ClothConfig(grid=grid))
    try:
        return np.asarray(sim.positions(), np.float32), np.asarray(sim.edges, np.int32)
    finally:
        sim.close()


def flat_cloth(grid: int) -> np.ndarray:
    """The flat cloth's positions (N, 3) float32."""
    return flat_mesh(grid)[0]


def flat_cloth_edges(grid: int) -> np.ndarray:
    """The cloth mesh's edges (E, 2) int32."""
    return flat_mesh(grid)[1]
