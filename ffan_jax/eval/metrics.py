"""Fold-quality metrics, in mm.

- `particle_distance`: FFN's metric, the mean over index-matched vertices of
  ||achieved_i - goal_i||. It punishes a fold that is the mirror image of the goal, and a goal
  that is merely rotated on the table.
- `aligned_distance`: the fair measure of fold *shape* on unaligned goals. It takes the minimum,
  over the 8 symmetries of the square vertex grid (relabelings of the goal), of the mean distance
  after the best rigid motion in the table plane (rotation about the vertical axis plus an xy
  translation), fitted by 2D Kabsch (least squares) on the matched vertices.

Both are pure JAX functions (jit- and vmap-safe). They raise on bad shapes or non-finite input
when called eagerly; under jit, non-finite input gives NaN, never a silently wrong finite number.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["aligned_distance", "grid_symmetries", "particle_distance", "planar_kabsch"]


@functools.lru_cache(maxsize=16)
def grid_symmetries(grid: int) -> np.ndarray:
    """(8, N) int32: perm[s, k] is the vertex that takes label k under grid symmetry s.

    Vertex k = i * grid + j. The 8 maps are the rotations and mirrors of the index square.
    """
    if grid < 2:
        raise ValueError(f"grid must be >= 2, got {grid}")
    n = grid
    i, j = np.divmod(np.arange(n * n), n)
    r = n - 1
    maps = [
        (i, j),
        (r - i, j),
        (i, r - j),
        (r - i, r - j),
        (j, i),
        (r - j, i),
        (j, r - i),
        (r - j, r - i),
    ]
    return np.stack([a * n + b for a, b in maps]).astype(np.int32)


# Larger coordinates are input errors, and their squares overflow float32.
MAX_COORD = 1e4


def _check(achieved, goal) -> tuple[jax.Array, jax.Array]:
    a = jnp.asarray(achieved)
    g = jnp.asarray(goal)
    if a.ndim != 2 or a.shape[-1] != 3 or a.shape != g.shape:
        raise ValueError(f"achieved and goal must both be (N, 3), got {a.shape} and {g.shape}")
    if a.shape[0] == 0:
        raise ValueError("point clouds are empty")
    if not isinstance(a, jax.core.Tracer) and not isinstance(g, jax.core.Tracer):
        if not (bool(jnp.all(jnp.isfinite(a))) and bool(jnp.all(jnp.isfinite(g)))):
            raise ValueError("achieved or goal contains NaN or inf")
        if max(float(jnp.max(jnp.abs(a))), float(jnp.max(jnp.abs(g)))) > MAX_COORD:
            raise ValueError(f"coordinates beyond +-{MAX_COORD:g} m: not a cloth on a table")
    return a.astype(jnp.float32), g.astype(jnp.float32)


def particle_distance(achieved, goal) -> jax.Array:
    """FFN's mean particle distance in mm: mean_i ||achieved_i - goal_i||."""
    a, g = _check(achieved, goal)
    return 1000.0 * jnp.mean(jnp.linalg.norm(a - g, axis=-1))


def planar_kabsch(src: jax.Array, dst: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Least-squares rotation about z and xy translation taking src (N, 3) onto dst (N, 3).

    Returns (theta, t) with t of shape (2,): dst_xy ~ R(theta) src_xy + t.
    """
    ms, md = src[:, :2].mean(0), dst[:, :2].mean(0)
    s, d = src[:, :2] - ms, dst[:, :2] - md  # (N, 2)
    h = jnp.einsum("ni,nj->ij", s, d)  # (2, 2) cross-covariance
    theta = jnp.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, sn = jnp.cos(theta), jnp.sin(theta)
    rot = jnp.array([[c, -sn], [sn, c]])
    return theta, md - rot @ ms


def _apply_planar(theta, t, x):
    c, s = jnp.cos(theta), jnp.sin(theta)
    xy = jnp.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1]], axis=-1) + t
    return jnp.concatenate([xy, x[:, 2:]], axis=-1)


@functools.partial(jax.jit, static_argnames=("grid",))
def _aligned(a, g, grid: int):
    perms = jnp.asarray(grid_symmetries(grid))  # (8, N)

    def one(perm):
        gp = g[perm]  # goal relabelled: (N, 3)
        theta, t = planar_kabsch(gp, a)
        return jnp.mean(jnp.linalg.norm(a - _apply_planar(theta, t, gp), axis=-1))

    return 1000.0 * jnp.min(jax.vmap(one)(perms))


def aligned_distance(achieved, goal, grid: int | None = None) -> jax.Array:
    """Alignment- and symmetry-invariant distance in mm (see module docstring).

    grid defaults to sqrt(N), which must be an integer.
    """
    a, g = _check(achieved, goal)
    n = a.shape[0]
    if grid is None:
        grid = int(round(n**0.5))
    if grid * grid != n:
        raise ValueError(f"N={n} points is not a square grid (grid={grid})")
    return _aligned(a, g, grid)
