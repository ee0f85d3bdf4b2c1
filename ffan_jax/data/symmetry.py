"""The labelling rule for goals that may be rotated: which of the 8 grid relabelings to learn.

A network sees point clouds, not vertex identities. A flat square goal rotated by 90 deg looks
exactly like the unrotated one, so an identity-based flow label ("turn the cloth 90 deg") could
not be learned: the net would average the symmetric answers. Rule, applied to every sample:

    among the 8 relabelings of the goal (rotations and mirrors of the vertex grid), take the one
    whose best planar rigid fit (rotation about z plus xy translation, 2D Kabsch) onto the
    observation leaves the smallest mean squared residual; among relabelings within `tie_mm`
    RMS of the best, take the one whose fitted rotation angle is smallest in magnitude.

The flow label is then relabelled_goal - observation. Pure JAX: jit- and vmap-safe.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ffan_jax.geometry import apply_planar, planar_kabsch

__all__ = ["canonical_relabel", "relabelings"]


def relabelings(x: jax.Array, grid: int) -> jax.Array:
    """(N, F) per-vertex values -> (8, N, F): x relabelled by each grid symmetry, in the order
    of `grid_symmetries` (out[s] == x[grid_symmetries(grid)[s]]), by flips and a transpose of
    the (grid, grid) vertex array rather than a gather, which is several times slower on CPU."""
    g = x.reshape(grid, grid, -1)
    t = jnp.swapaxes(g, 0, 1)
    out = [g, g[::-1], g[:, ::-1], g[::-1, ::-1], t, t[:, ::-1], t[::-1], t[::-1, ::-1]]
    return jnp.stack(out).reshape(8, grid * grid, -1)


@functools.partial(jax.jit, static_argnames=("grid",))
def canonical_relabel(obs: jax.Array, goal: jax.Array, grid: int, tie_mm: float = 1.0):
    """obs, goal: (N, 3). Returns (relabelled goal (N, 3), chosen symmetry index, angle)."""
    relabelled = relabelings(goal, grid)  # (8, N, 3)

    def fit(gp):
        theta, t = planar_kabsch(gp, obs)
        resid = jnp.mean(jnp.sum((obs - apply_planar(theta, t, gp)) ** 2, axis=-1))
        return jnp.sqrt(resid), theta

    rms, theta = jax.vmap(fit)(relabelled)  # (8,), (8,)
    near = rms <= jnp.min(rms) + tie_mm * 1e-3
    # Smallest |angle| among the near-best; exact ties fall to the lowest index (identity first).
    score = jnp.where(near, jnp.abs(theta), jnp.inf)
    s = jnp.argmin(score)
    return relabelled[s], s, theta[s]
