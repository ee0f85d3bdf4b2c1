"""Cross-attention from observation nodes to goal nodes (multi-head, pre-norm, residual), and
DCP's full Transformer (self-attention on each cloud, then cross-attention, with feed-forward
layers) built from it.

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

from ffan_jax.errors import InputError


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

    def __init__(
        self,
        width: int,
        heads: int,
        *,
        rngs: nnx.Rngs,
        query_block: int = 0,
        zero_out: bool = False,
    ):
        """zero_out: the output projection starts at zero (a residual block that starts as the
        identity)."""
        if width % heads:
            raise InputError(f"width {width} must be divisible by heads {heads}")
        self.heads, self.query_block = heads, query_block
        d = width // heads
        self.norm_q = nnx.LayerNorm(width, rngs=rngs)
        self.norm_kv = nnx.LayerNorm(width, rngs=rngs)
        self.q = nnx.LinearGeneral(width, (heads, d), rngs=rngs)
        self.k = nnx.LinearGeneral(width, (heads, d), rngs=rngs)
        self.v = nnx.LinearGeneral(width, (heads, d), rngs=rngs)
        init = {"kernel_init": nnx.initializers.zeros} if zero_out else {}
        self.out = nnx.LinearGeneral((heads, d), width, axis=(-2, -1), rngs=rngs, **init)

    def __call__(
        self, obs: jax.Array, goal: jax.Array, goal_mask: jax.Array | None = None
    ) -> jax.Array:
        xo, xg = self.norm_q(obs), self.norm_kv(goal)
        q, k, v = self.q(xo), self.k(xg), self.v(xg)  # (B, N, H, D)
        return self.out(attend(q, k, v, self.query_block, goal_mask))  # (B, N, F)


class FeedForward(nnx.Module):
    """x (B, N, F) -> (B, N, F): LayerNorm, Dense(F, mult F), ReLU, Dense(mult F, F)."""

    def __init__(self, width: int, *, rngs: nnx.Rngs, mult: int = 2, zero_out: bool = False):
        self.norm = nnx.LayerNorm(width, rngs=rngs)
        self.up = nnx.Linear(width, mult * width, rngs=rngs)
        init = {"kernel_init": nnx.initializers.zeros} if zero_out else {}
        self.down = nnx.Linear(mult * width, width, rngs=rngs, **init)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.down(jax.nn.relu(self.up(self.norm(x))))


class DCPTransformer(nnx.Module):
    """The Transformer of Deep Closest Point (Wang and Solomon 2019), which the paper cites as T's
    inspiration: one encoder layer over the goal and one decoder layer over the observation,
    pre-norm with residuals.

    - encoder: g = c'_g + SA(c'_g); g = g + FF(g)  (goal nodes attend to goal nodes)
    - decoder: o = c'_o + SA(c'_o); o = o + CA(o, g); o = o + FF(o)

    obs (B, N, F), goal (B, M, F) -> c' = o - c'_o (B, N, F), so that the caller's
    c'' = c'_o + c' is the decoder's output, as in DCP. The self-attention gives every node the
    whole cloud as context, which the two-hop GAT encoder cannot. Three attentions instead of
    one: about three times the plain cross-attention's cost.
    """

    def __init__(self, width: int, heads: int, *, rngs: nnx.Rngs, query_block: int = 0):
        def mha():
            return CrossAttention(width, heads, rngs=rngs, query_block=query_block)

        self.goal_self, self.goal_ff = mha(), FeedForward(width, rngs=rngs)
        self.obs_self, self.cross, self.obs_ff = mha(), mha(), FeedForward(width, rngs=rngs)

    def __call__(self, obs: jax.Array, goal: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        """mask (B, N), optional: 0 for padded nodes (one mesh, so one mask for both clouds)."""
        g = goal + self.goal_self(goal, goal, mask)
        g = g + self.goal_ff(g)
        o = obs + self.obs_self(obs, obs, mask)
        o = o + self.cross(o, g, mask)
        o = o + self.obs_ff(o)
        return o - obs


class CrossBlock(nnx.Module):
    """One more round of matching after T: o = o + CA(o, g); o = o + FF(o), both residual and
    starting at zero, so that a FlowNet given blocks starts as the FlowNet it was (a
    transformer decoder layer without the self-attention). The observation's features, already
    informed by the goal, query the goal again."""

    def __init__(self, width: int, heads: int, *, rngs: nnx.Rngs, query_block: int = 0):
        self.cross = CrossAttention(width, heads, rngs=rngs, query_block=query_block, zero_out=True)
        self.ff = FeedForward(width, rngs=rngs, zero_out=True)

    def __call__(self, obs: jax.Array, goal: jax.Array, goal_mask: jax.Array | None = None):
        o = obs + self.cross(obs, goal, goal_mask)
        return o + self.ff(o)
