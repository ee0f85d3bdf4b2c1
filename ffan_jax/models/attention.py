"""Cross-attention from observation nodes to goal nodes (multi-head, pre-norm, residual).

The softmax over (B, H, N, N) logits dominates training cost on CPU: written plainly, its
backward pass streams several N x N arrays through memory. `query_block` > 0 maps over blocks of
queries with `lax.map`, each block rematerialised under `jax.checkpoint`, so only a
(B, H, block, N) slab is live at a time and the backward recomputes it instead of storing all of
it. The maths is unchanged: every query still attends over all N keys.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx


def _attend(q, k, v, kv_mask=None):
    # q (B, Q, H, D), k/v (B, N, H, D), kv_mask (B, N) -> (B, Q, H, D)
    logits = jnp.einsum("bqhd,bnhd->bhqn", q, k)  # (B, H, Q, N)
    if kv_mask is not None:
        logits = jnp.where(kv_mask[:, None, None, :] > 0, logits, -1e9)
    w = jax.nn.softmax(logits, axis=-1)
    return jnp.einsum("bhqn,bnhd->bqhd", w, v)


def attend(q, k, v, query_block: int = 0, kv_mask=None):
    """Scaled dot-product attention, optionally blocked over queries (see module docstring).

    kv_mask (B, N), optional: keys with mask 0 (padding) get no attention.
    """
    q = q * (q.shape[-1] ** -0.5)
    n = q.shape[1]
    if query_block <= 0 or query_block >= n:
        return _attend(q, k, v, kv_mask)
    nb = -(-n // query_block)
    pad = nb * query_block - n
    qp = jnp.pad(q, ((0, 0), (0, pad), (0, 0), (0, 0)))
    blocks = qp.reshape(q.shape[0], nb, query_block, *q.shape[2:]).swapaxes(
        0, 1
    )  # (nb, B, Qb, H, D)
    step = jax.checkpoint(lambda qb: _attend(qb, k, v, kv_mask))
    out = jax.lax.map(step, blocks)  # (nb, B, Qb, H, D)
    out = out.swapaxes(0, 1).reshape(q.shape[0], nb * query_block, *q.shape[2:])
    return out[:, :n]


class CrossAttention(nnx.Module):
    """obs (B, N, F), goal (B, M, F) -> (B, N, F): multi-head attention from obs to goal."""

    def __init__(self, width: int, heads: int, *, rngs: nnx.Rngs, query_block: int = 0):
        if width % heads:
            raise ValueError(f"width {width} must be divisible by heads {heads}")
        self.heads, self.query_block = heads, query_block
        d = width // heads
        self.norm_q = nnx.LayerNorm(width, rngs=rngs)
        self.norm_kv = nnx.LayerNorm(width, rngs=rngs)
        self.q = nnx.LinearGeneral(width, (heads, d), rngs=rngs)
        self.k = nnx.LinearGeneral(width, (heads, d), rngs=rngs)
        self.v = nnx.LinearGeneral(width, (heads, d), rngs=rngs)
        self.out = nnx.LinearGeneral((heads, d), width, axis=(-2, -1), rngs=rngs)

    def __call__(
        self, obs: jax.Array, goal: jax.Array, goal_mask: jax.Array | None = None
    ) -> jax.Array:
        xo, xg = self.norm_q(obs), self.norm_kv(goal)
        q, k, v = self.q(xo), self.k(xg), self.v(xg)  # (B, N, H, D)
        return self.out(attend(q, k, v, self.query_block, goal_mask))  # (B, N, F)
