"""Fold-quality metrics, in mm.

- `particle_distance`: FFN's metric, the mean over index-matched vertices of
  ||achieved_i - goal_i||. It punishes a fold that is the mirror image of the goal, and a goal
  that is merely rotated on the table.
- `aligned_distance`: the fair measure of fold *shape* on unaligned goals. It takes the minimum,
  over the 8 symmetries of the square vertex grid (relabelings of the goal), of the mean distance
  after the best rigid motion in the table plane (rotation about the vertical axis plus an xy
  translation), fitted by 2D Kabsch (least squares) on the matched vertices.

Both are pure JAX functions (jit- and vmap-safe). They raise on bad shapes or non-finite input
when called eagerly (`ffan_jax.geometry.check_clouds`); under jit, non-finite input gives NaN,
never a silently wrong finite number.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ffan_jax.errors import InputError
from ffan_jax.geometry import apply_planar, check_clouds, grid_symmetries, planar_kabsch

__all__ = ["aligned_distance", "aligned_goal", "particle_distance"]


def _check(achieved, goal) -> tuple[jax.Array, jax.Array]:
    check_clouds(floating=False, achieved=achieved, goal=goal)
    return jnp.asarray(achieved, jnp.float32), jnp.asarray(goal, jnp.float32)


def particle_distance(achieved, goal) -> jax.Array:
    """FFN's mean particle distance in mm: mean_i ||achieved_i - goal_i||."""
    a, g = _check(achieved, goal)
    return 1000.0 * jnp.mean(jnp.linalg.norm(a - g, axis=-1))


def _fit(a, g, perm):
    """The goal relabelled by `perm` and moved by its planar fit onto a, and the mean
    distance left (m)."""
    gp = g[perm]  # goal relabelled: (N, 3)
    theta, t = planar_kabsch(gp, a)
    moved = apply_planar(theta, t, gp)
    return jnp.mean(jnp.linalg.norm(a - moved, axis=-1)), moved


@functools.partial(jax.jit, static_argnames=("grid",))
def _aligned(a, g, grid: int):
    perms = jnp.asarray(grid_symmetries(grid))  # (8, N)
    return 1000.0 * jnp.min(jax.vmap(lambda p: _fit(a, g, p)[0])(perms))


@functools.partial(jax.jit, static_argnames=("grid",))
def _aligned_goal(a, g, grid: int):
    perms = jnp.asarray(grid_symmetries(grid))  # (8, N)
    err, moved = jax.vmap(lambda p: _fit(a, g, p))(perms)
    return moved[jnp.argmin(err)]


def _grid(a, grid: int | None) -> int:
    n = a.shape[0]
    if grid is None:
        grid = int(round(n**0.5))
    if grid * grid != n:
        raise InputError(f"N={n} points is not a square grid (grid={grid})")
    return grid


def aligned_distance(achieved, goal, grid: int | None = None) -> jax.Array:
    """Alignment- and symmetry-invariant distance in mm (see module docstring).

    grid defaults to sqrt(N), which must be an integer.
    """
    a, g = _check(achieved, goal)
    return _aligned(a, g, _grid(a, grid))


def aligned_goal(achieved, goal, grid: int | None = None) -> jax.Array:
    """The goal as `aligned_distance` compares it: relabelled by the best of the 8 grid
    symmetries and moved by its planar fit onto `achieved` (N, 3)."""
    a, g = _check(achieved, goal)
    return _aligned_goal(a, g, _grid(a, grid))
