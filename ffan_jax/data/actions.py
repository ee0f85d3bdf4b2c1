"""The random fold actions of the data generator, in the manner of FFN's (unreleased) one.

The action distribution (`ActionConfig`, all documented in docs/data.md):
- pick 1 is near a cloth corner with probability `corner_prob` (a corner vertex, moved up to
  `corner_jitter` grid cells along each grid axis), otherwise any vertex;
- with probability `bimanual_prob` a second arm picks another vertex drawn the same way (another
  corner when near corners); if the two picks are closer than `min_pick_separation` the action
  is single-arm, as FFN drops arm 2;
- the place direction is perpendicular to the pick1-pick2 line, on the side of the cloth centre
  (single-arm: from the pick towards the cloth centre), turned by up to `direction_noise_deg`;
- the distance is uniform in [`min_distance`, `max_distance`], and both arms move by the same
  displacement.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ffan_jax.geometry import corner_ij, rotate_vectors

__all__ = ["ActionConfig", "sample_action"]


@dataclasses.dataclass(frozen=True)
class ActionConfig:
    corner_prob: float = 0.9
    corner_jitter: int = 2  # grid cells
    bimanual_prob: float = 0.8
    min_pick_separation: float = 0.08  # m (FFN: 30 px at 2.7 mm/px)
    direction_noise_deg: float = 20.0
    min_distance: float = 0.07  # m (FFN: 7-40 cm)
    max_distance: float = 0.30  # m; our 29 cm cloth, so longer carries only drag it
    min_actions: int = 3
    max_actions: int = 5


def _draw_pick(rng, grid: int, acfg: ActionConfig, exclude_corner: int | None):
    """A pick vertex index and the corner it came from (-1 for a uniform pick)."""
    if rng.random() < acfg.corner_prob:
        choices = [c for c in range(4) if c != exclude_corner]
        c = int(rng.choice(choices))
        ij = corner_ij(grid)[c] + rng.integers(-acfg.corner_jitter, acfg.corner_jitter + 1, 2)
        ij = np.clip(ij, 0, grid - 1)
        return int(ij[0] * grid + ij[1]), c
    return int(rng.integers(grid * grid)), -1


def sample_action(
    rng: np.random.Generator,
    positions: np.ndarray,
    grid: int,
    acfg: ActionConfig,
    workspace: float = 0.45,
):
    """Draw one action on the cloth at `positions` (N, 3).

    Returns (pick_vertex (2,) int with -1 for an inactive arm, pick points (2, 3),
    place points (2, 3)), with NaN rows for an inactive arm.
    """
    v1, c1 = _draw_pick(rng, grid, acfg, None)
    v2 = -1
    if rng.random() < acfg.bimanual_prob:
        v2, _ = _draw_pick(rng, grid, acfg, c1 if c1 >= 0 else None)
        sep = np.linalg.norm(positions[v1, :2] - positions[v2, :2])
        if v2 == v1 or sep < acfg.min_pick_separation:
            v2 = -1
    centre = positions[:, :2].mean(0)
    p1 = positions[v1, :2]
    if v2 >= 0:
        p2 = positions[v2, :2]
        line = p2 - p1
        normal = np.array([-line[1], line[0]]) / (np.linalg.norm(line) + 1e-12)
        mid = 0.5 * (p1 + p2)
        if np.dot(centre - mid, normal) < 0:
            normal = -normal
        direction = normal
    else:
        to_c = centre - p1
        norm = np.linalg.norm(to_c)
        direction = (
            to_c / norm
            if norm > 1e-6
            else rotate_vectors(np.array([1.0, 0.0]), np.deg2rad(rng.uniform(0, 360)))
        )
    direction = rotate_vectors(
        direction, np.deg2rad(rng.uniform(-acfg.direction_noise_deg, acfg.direction_noise_deg))
    )
    dist = rng.uniform(acfg.min_distance, acfg.max_distance)
    verts = np.array([v1, v2])
    pick = np.full((2, 3), np.nan)
    place = np.full((2, 3), np.nan)
    for k, v in enumerate(verts):
        if v < 0:
            continue
        pick[k] = positions[v]
        xy = np.clip(positions[v, :2] + dist * direction, -workspace, workspace)
        place[k] = (xy[0], xy[1], 0.0)
    return verts, pick, place
