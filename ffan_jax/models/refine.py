"""Local flow refinement (issue 17, docs/camera.md, "Local refinement"): a correction to each
point's flow read from the goal points nearest its predicted destination.

On camera clouds the FlowNet's flow at the cloth's corners, where the picks are, falls short
by 2-3 cm along its direction while inner points are off by under 1 cm (docs/camera.md,
`along_flow_error_by_radius_mm`); a guess at why is that its cross-attention averages over the
goal, and a softmax average lands inside a cloud's outline. `LocalRefine` looks where the flow
sends each observed point, at that destination's `neighbours` nearest real goal points, and
from their offsets to it (in cm), their features and the point's own, predicts a correction to
the flow: a PointNet over the neighbourhood (one shared layer, max- and mean-pooled), as a
scene-flow network's refinement stage reads a local cost volume. Its last layer starts at
zero, so a FlowNet that gains it starts as the FlowNet it was.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ffan_jax.errors import InputError

# Offsets from the destination to its goal neighbours, in the network's decimetres: x 10, cm.
_OFFSET_SCALE = 10.0


class LocalRefine(nnx.Module):
    """(c_o (B, N, F), dest (B, N, 3), goal (B, M, 3), c_g (B, M, F), goal_mask (B, M)) ->
    a flow correction (B, N, 3), positions in the network's units."""

    def __init__(self, width: int, neighbours: int, *, rngs: nnx.Rngs):
        if not isinstance(neighbours, int) or neighbours < 1:
            raise InputError(f"refine_neighbours must be an integer >= 1, got {neighbours!r}")
        self.neighbours = neighbours
        self.obs_in = nnx.Linear(width, width, rngs=rngs)
        self.goal_in = nnx.Linear(width, width, use_bias=False, rngs=rngs)
        self.offset_in = nnx.Linear(3, width, use_bias=False, rngs=rngs)
        self.hidden = nnx.Linear(3 * width, width, rngs=rngs)
        self.out = nnx.Linear(width, 3, kernel_init=nnx.initializers.zeros, rngs=rngs)

    def __call__(self, c_o, dest, goal, c_g, goal_mask=None):
        m = goal.shape[1]
        k = min(self.neighbours, m)
        dest = jax.lax.stop_gradient(dest)  # where to look; the correction itself is learnt
        d2 = jnp.sum((dest[:, :, None, :] - goal[:, None, :, :]) ** 2, axis=-1)  # (B, N, M)
        real = jnp.ones(goal.shape[:2], bool) if goal_mask is None else goal_mask > 0
        neg, idx = jax.lax.top_k(jnp.where(real[:, None, :], -d2, -jnp.inf), k)  # (B, N, k)
        found = jnp.isfinite(neg)[..., None]  # a goal with fewer than k real points
        take = jax.vmap(lambda x, i: x[i])  # per sample: (M, D), (N, k) -> (N, k, D)
        offset = _OFFSET_SCALE * (take(goal, idx) - dest[:, :, None, :])
        h = jax.nn.relu(
            self.obs_in(c_o)[:, :, None, :] + take(self.goal_in(c_g), idx) + self.offset_in(offset)
        )  # (B, N, k, F)
        h_max = jnp.max(jnp.where(found, h, 0.0), axis=2)
        h_mean = jnp.sum(jnp.where(found, h, 0.0), axis=2) / jnp.maximum(jnp.sum(found, 2), 1)
        pooled = jnp.concatenate([c_o, h_max, h_mean], axis=-1)
        return self.out(jax.nn.relu(self.hidden(pooled)))
