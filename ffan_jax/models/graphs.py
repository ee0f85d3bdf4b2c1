"""Graphs over point clouds, for clouds with no mesh: each point's k nearest neighbours, built in
JAX (jit-safe) and padded to a fixed size, as a `jraph.GraphsTuple`.

A cloud of up to N points comes padded to N with a mask of its real points (`sim.observe.
pad_cloud`). Every real point gets k edges, from its k nearest real points (itself excluded);
with `radius`, a neighbour farther than that is replaced by the point itself, so the graph is a
radius graph capped at k. A padded point's k edges are loops on itself. The edge count is
therefore always N * k, whatever the cloud, and a jitted model compiles once per (N, k). The
GAT layers add every node's own loop anyway, so loops in place of missing neighbours add
nothing but weight on the node's own features.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jraph

from ffan_jax.errors import InputError

__all__ = ["GRAPHS", "batch_neighbour_graph", "neighbour_edges", "neighbour_graph"]

GRAPHS = ("knn", "radius")


def neighbour_edges(points: jax.Array, mask: jax.Array, k: int, radius: float | None = None):
    """(senders, receivers), each (N * k,) int32, of the k-nearest-neighbour (or, with
    `radius`, capped radius) graph of the real points of `points` (N, 3), `mask` (N,)."""
    if points.ndim != 2 or points.shape[-1] != 3 or mask.shape != points.shape[:1]:
        raise InputError(
            f"points must be (N, 3) and mask (N,), got {points.shape} and {mask.shape}"
        )
    n = points.shape[0]
    if k < 1 or k >= n:
        raise InputError(f"k must be in [1, N), got k={k} for N={n}")
    mask = mask.astype(bool)
    d2 = jnp.sum((points[:, None, :] - points[None, :, :]) ** 2, axis=-1)  # (N, N)
    idx = jnp.arange(n)
    usable = mask[None, :] & (idx[None, :] != idx[:, None])  # real senders, not itself
    neg, nbr = jax.lax.top_k(jnp.where(usable, -d2, -jnp.inf), k)  # (N, k) nearest first
    keep = jnp.isfinite(neg) & mask[:, None]
    if radius is not None:
        keep = keep & (-neg <= radius * radius)
    senders = jnp.where(keep, nbr, idx[:, None]).astype(jnp.int32)
    receivers = jnp.broadcast_to(idx[:, None], (n, k)).astype(jnp.int32)
    return senders.reshape(-1), receivers.reshape(-1)


def neighbour_graph(
    points: jax.Array, mask: jax.Array, k: int = 8, radius: float | None = None
) -> jraph.GraphsTuple:
    """One cloud's `neighbour_edges` as a GraphsTuple with no node features (the models take
    the positions separately), n_node = N and n_edge = N * k."""
    s, r = neighbour_edges(points, mask, k, radius)
    n = points.shape[0]
    return jraph.GraphsTuple(
        nodes=None,
        edges=None,
        senders=s,
        receivers=r,
        n_node=jnp.array([n], jnp.int32),
        n_edge=jnp.array([n * k], jnp.int32),
        globals=None,
    )


def batch_neighbour_graph(
    points: jax.Array, mask: jax.Array, k: int = 8, radius: float | None = None
) -> jraph.GraphsTuple:
    """B clouds (B, N, 3) with masks (B, N) -> one GraphsTuple of B graphs of N nodes, node
    b * N + i being cloud b's point i (the layout of the models' batched inputs)."""
    b, n = points.shape[:2]
    s, r = jax.vmap(lambda p, m: neighbour_edges(p, m, k, radius))(points, mask)  # (B, N k)
    offset = (jnp.arange(b, dtype=jnp.int32) * n)[:, None]
    return jraph.GraphsTuple(
        nodes=None,
        edges=None,
        senders=(s + offset).reshape(-1),
        receivers=(r + offset).reshape(-1),
        n_node=jnp.full((b,), n, jnp.int32),
        n_edge=jnp.full((b,), n * k, jnp.int32),
        globals=None,
    )
