"""Scripted reference folds on the square grid, as vertex-index actions.

Vertex k = i * grid + j sits at x = -side/2 + i * spacing, y = -side/2 + j * spacing.
"""

from __future__ import annotations

import numpy as np


def corner_indices(grid: int) -> dict[str, int]:
    """Corner vertex indices by name: x- / x+ and y- / y+."""
    n = grid
    return {
        "x-y-": 0,
        "x-y+": n - 1,
        "x+y-": (n - 1) * n,
        "x+y+": n * n - 1,
    }


def half_fold_action(grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Fold the x- half onto the x+ half: the two x- corners go onto the two x+ corners."""
    c = corner_indices(grid)
    return np.array([c["x-y-"], c["x-y+"]]), np.array([c["x+y-"], c["x+y+"]])


def diagonal_fold_action(grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Single-arm triangle fold: corner x-y- onto the opposite corner x+y+."""
    c = corner_indices(grid)
    return np.array([c["x-y-"], -1]), np.array([c["x+y+"], -1])
