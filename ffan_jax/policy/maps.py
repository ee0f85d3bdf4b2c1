"""Networks averaged over in-plane maps of the scene (`PolicyConfig.flow_average`,
`pick_average`, `turns`): each map M moves the scene as x -> M (x - c) + c about the
observation's centroid c, the network runs on the mapped scene, and its output is mapped back."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.geometry import map_xy
from ffan_jax.policy.config import FLOW_AVERAGES, PolicyConfig

__all__ = ["flow_averaged", "map_averaged", "map_best_picks", "second_pass_maps"]


def map_averaged(fn: Callable, obs: jax.Array, maps, centre=None) -> Callable:
    """fn(o, vectors, points) -> per-vertex output averaged over the scene mapped in-plane by
    each orthogonal 2 x 2 matrix M of `maps` (x -> M (x - c) + c, c obs's xy centroid).

    The returned g(vectors, points) calls fn(mapped obs, mapped `vectors` (N, 3) flow-like
    arrays (x -> M x), mapped `points` (..., 3) positions) for each map; fn's output is (N,)
    logits (kept) or (N, 3) flows (mapped back by M^T), and their mean is returned. vectors and
    points may be None (not passed on). A single identity map is fn itself. `centre` (2,): the
    pivot, for a padded cloud its real points' centroid (default obs's)."""
    maps = [np.asarray(m, np.float32) for m in maps]
    if len(maps) == 1 and np.array_equal(maps[0], np.eye(2)):
        return lambda vectors=None, points=None: fn(obs, vectors, points)
    centre = jnp.mean(obs[:, :2], axis=0) if centre is None else centre
    zero = jnp.zeros(2)

    def g(vectors=None, points=None):
        outs = []
        for m in maps:
            v = None if vectors is None else map_xy(vectors, m, zero)
            p = None if points is None else map_xy(points.reshape(-1, 3), m, centre)
            p = None if points is None else p.reshape(points.shape)
            out = fn(map_xy(obs, m, centre), v, p)
            outs.append(out if out.ndim == 1 else map_xy(out, m.T, zero))
        return sum(outs) / len(maps)

    return g


def map_best_picks(logits1: Callable, logits2: Callable, obs, flow, maps, centre=None):
    """`PolicyConfig.pick_combine` "best": the picks (v1, v2) of the scene mapped in-plane by
    the one orthogonal 2 x 2 matrix M of `maps` (x -> M (x - c) + c, c obs's xy centroid; flow
    -> M flow) on which PickNet is surest of its pair.

    logits1(o, f, None) and logits2(o, f, p1) -> (N,) logits, as `map_averaged`'s fn. On each
    mapped scene v1 = argmax logits1 and v2 = argmax logits2 given the mapped pick obs[v1]; the
    map kept is the one with the largest log sigmoid(logits1[v1]) + log sigmoid(logits2[v2]),
    PickNet's (trained as per-vertex probabilities) log-likelihood of its two picks. The maps
    move positions only, so a vertex id means the same vertex under every map. A single
    identity map gives the plain argmax picks. `centre` (2,): the pivot, for a padded cloud
    its real points' centroid (default obs's)."""
    maps = [np.asarray(m, np.float32) for m in maps]
    centre = jnp.mean(obs[:, :2], axis=0) if centre is None else centre
    zero = jnp.zeros(2)
    v1s, v2s, scores = [], [], []
    for m in maps:
        o, f = map_xy(obs, m, centre), map_xy(flow, m, zero)
        l1 = logits1(o, f, None)
        v1 = jnp.argmax(l1)
        l2 = logits2(o, f, o[v1])
        v2 = jnp.argmax(l2)
        v1s.append(v1)
        v2s.append(v2)
        scores.append(jax.nn.log_sigmoid(l1[v1]) + jax.nn.log_sigmoid(l2[v2]))
    best = jnp.argmax(jnp.stack(scores))
    return jnp.stack(v1s)[best], jnp.stack(v2s)[best]


def flow_averaged(
    flow_fn: Callable, obs: jax.Array, goal: jax.Array, maps, centre=None
) -> jax.Array:
    """`PolicyConfig.flow_average`: the mean over the orthogonal 2 x 2 matrices M of `maps` of
    M^T flow_fn(M obs, M goal), both clouds mapped in-plane about obs's xy centroid (per cloud
    for a batch). flow_fn(obs, goal) -> flow, all (..., N, 3). A single identity map is
    flow_fn itself, untouched by float rounding. `centre` (2,): the pivot, for a padded cloud
    its real points' centroid (default obs's)."""
    maps = [np.asarray(m, np.float32) for m in maps]
    if len(maps) == 1 and np.array_equal(maps[0], np.eye(2)):
        return flow_fn(obs, goal)
    if centre is None:
        centre = jnp.mean(obs[..., :2], axis=-2, keepdims=True)
    zero = jnp.zeros(2)
    out = [
        map_xy(flow_fn(map_xy(obs, m, centre), map_xy(goal, m, centre)), m.T, zero) for m in maps
    ]
    return sum(out) / len(maps)


def second_pass_maps(cfg: PolicyConfig, average: str | None = None) -> list[np.ndarray]:
    """The maps the second pass's flow is averaged over: each of `cfg.turns` evenly spaced turns
    composed with each of `FLOW_AVERAGES[average]` (default `cfg.flow_average`; the picks'
    maps pass `cfg.pick_average`)."""
    turns = [2.0 * np.pi * k / cfg.turns for k in range(cfg.turns)]
    return [
        np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ np.asarray(m)
        for a in turns
        for m in FLOW_AVERAGES[cfg.flow_average if average is None else average]
    ]
