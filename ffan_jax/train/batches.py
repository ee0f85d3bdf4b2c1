"""Training batches: the arrays a train step takes, and what the step does to them.

- `graph_arrays`, `host_arrays`, `device_arrays`: a loader batch split into its mesh graph and
  its per-sample arrays;
- `augment_goals`: the goals' random rotation and relabelling (`ffan_jax.data.loader`);
- `procedural_mix`, `procedural_pick_mix`, `procedural_fraction`, `procedural_only`: samples
  replaced in the step by procedural folds (`ffan_jax.data.procedural`);
- `turn_scenes`, `map_scenes`: whole scenes turned or mapped in the table plane (PickNet);
- `placeholder_split`, `optional_split`: the splits of a stage that draws every sample.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.data.loader import FoldDataset, augment_goal, load_split
from ffan_jax.data.procedural import (
    ProceduralConfig,
    procedural_pick_samples,
    procedural_samples,
)
from ffan_jax.geometry import map_xy, rotate_xy
from ffan_jax.sim.folds import flat_mesh

__all__ = [
    "augment_goals",
    "device_arrays",
    "graph_arrays",
    "host_arrays",
    "map_scenes",
    "optional_split",
    "placeholder_split",
    "procedural_fraction",
    "procedural_mix",
    "procedural_only",
    "procedural_pick_mix",
    "turn_scenes",
]


def graph_arrays(batch):
    g = batch["graph"]
    return g._replace(
        nodes=None, senders=jnp.asarray(g.senders), receivers=jnp.asarray(g.receivers)
    )


def augment_goals(batch, keys, grid: int, aug: dict):
    """Rotate/translate the batch's goals (vmapped) and relabel them; returns goal, flow.

    keys: (B, 2) one PRNG key per sample, so a sample's augmentation does not depend on how the
    batch is split across devices.
    """
    if not aug.get("rotate", False):
        return batch["goal"], batch["flow"]
    goal, flow, _ = jax.vmap(
        lambda k, o, g, pv: augment_goal(
            k,
            o,
            g,
            pv,
            grid,
            aug["max_angle_deg"],
            aug["max_translation"],
            relabel=aug.get("relabel", True),
            aligned_fraction=aug.get("aligned_fraction", 0.0),
        )
    )(keys, batch["obs"], batch["goal"], batch["pick_vertex"])
    return goal, flow


def procedural_mix(batch, keys, flat, grid: int, pcfg: ProceduralConfig):
    """Replace each sample whose batch["procedural"] is 1 by a fresh procedural fold (drawn
    from its own key), with no pick vertex (so no pick weighting) and an aligned goal: the
    rotation augmentation that follows treats both kinds alike."""
    pkeys = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)
    p_obs, p_goal = procedural_samples(pkeys, jnp.asarray(flat), grid, pcfg)
    use = batch["procedural"] > 0  # (B,)
    sel = use[:, None, None]
    obs = jnp.where(sel, p_obs, batch["obs"])
    goal = jnp.where(sel, p_goal, batch["goal"])
    pick_vertex = jnp.where(use[:, None], -1, batch["pick_vertex"])
    return {**batch, "obs": obs, "goal": goal, "flow": goal - obs, "pick_vertex": pick_vertex}


def procedural_pick_mix(batch, keys, flat, grid: int, pcfg: ProceduralConfig):
    """PickNet's `procedural_mix`: each sample whose batch["procedural"] is 1 becomes a fresh
    single procedural fold with the grasp that makes it (`procedural_pick_samples`)."""
    pkeys = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)
    p_obs, p_goal, p_pick, p_arms = procedural_pick_samples(pkeys, jnp.asarray(flat), grid, pcfg)
    use = batch["procedural"] > 0  # (B,)
    sel = use[:, None, None]
    obs = jnp.where(sel, p_obs, batch["obs"])
    goal = jnp.where(sel, p_goal, batch["goal"])
    pick_vertex = jnp.where(use[:, None], p_pick, batch["pick_vertex"])
    arms = jnp.where(use[:, None], p_arms, batch["arms"])
    out = {**batch, "obs": obs, "goal": goal, "pick_vertex": pick_vertex, "arms": arms}
    if "flow" in batch:
        out["flow"] = jnp.where(sel, p_goal - p_obs, batch["flow"])
    return out


def procedural_only(fcfg: dict) -> bool:
    """True when every sample of a FlowNet stage (FFAN's or FFN's) is procedural, during
    pretraining and after."""
    p = fcfg.get("procedural")
    return bool(p) and float(p.get("fraction", 0.0)) >= 1.0


def placeholder_split(grid: int, batch_size: int):
    """A one-batch split of flat clouds for procedural-only training: every sample is
    replaced in the step, so only its shapes and the mesh matter."""
    flat, edges = flat_mesh(grid)
    b, n = batch_size, len(flat)
    arrays = {
        "obs": np.broadcast_to(flat, (b, n, 3)).copy(),
        "goal": np.broadcast_to(flat, (b, n, 3)).copy(),
        "flow": np.zeros((b, n, 3), np.float32),
        "pick_vertex": np.full((b, 2), -1, np.int32),
        "pick": np.full((b, 2, 3), np.nan, np.float32),
        "place": np.full((b, 2, 3), np.nan, np.float32),
        "arms": np.zeros((b, 2), bool),
        "episode": np.zeros(b, np.int32),
        "step": np.zeros(b, np.int32),
    }
    return FoldDataset(arrays, edges, grid, [])


def optional_split(data_dir: str, split: str):
    try:
        return load_split(data_dir, split)
    except FileNotFoundError:
        return None


def procedural_fraction(fcfg: dict, step: int) -> float:
    """The share of procedural samples at `step`: 1 during `pretrain_steps`, then `fraction`
    (flownet.procedural; 0 without it)."""
    p = fcfg.get("procedural")
    if not p:
        return 0.0
    return 1.0 if step < p.get("pretrain_steps", 0) else float(p.get("fraction", 0.0))


def _scenes_moved(batch: dict, keys: jax.Array, one: Callable) -> dict:
    """`batch` with one(key, obs, goal, flow) -> (obs, goal, flow) applied per sample; the
    flow, when the batch has none, is goal - obs."""
    flow = batch.get("flow", batch["goal"] - batch["obs"])
    obs, goal, flow = jax.vmap(one)(keys, batch["obs"], batch["goal"], flow)
    out = dict(batch, obs=obs, goal=goal)
    if "flow" in batch:
        out["flow"] = flow
    return out


def turn_scenes(batch: dict, keys: jax.Array, max_angle_deg: float) -> dict:
    """`batch` with each sample's scene turned in-plane by a uniform angle in +-max_angle_deg
    about its observation's centroid (xy): obs and goal as points, flow as vectors
    (`ffan_jax.policy`'s turn, the one `PolicyConfig.turns` uses). keys (B, 2) one PRNG key per
    sample. Picks are vertex indices, so the labels need no change."""

    def one(key, obs, goal, flow):
        a = jnp.deg2rad(jax.random.uniform(key, (), minval=-max_angle_deg, maxval=max_angle_deg))
        centre = jnp.mean(obs[:, :2], axis=0)
        return (
            rotate_xy(obs, a, centre),
            rotate_xy(goal, a, centre),
            rotate_xy(flow, a, jnp.zeros(2)),
        )

    return _scenes_moved(batch, keys, one)


def map_scenes(batch: dict, keys: jax.Array, maps) -> dict:
    """`batch` with each sample's scene mapped in-plane by one of the orthogonal 2 x 2 matrices
    `maps` (M: x -> M (x - c) + c about the observation's xy centroid c, flow -> M flow),
    drawn uniformly per sample from its key (`jax.random.fold_in(key, 1)`, apart from the
    draws of `turn_scenes` and the procedural mix). keys (B, 2) one PRNG key per sample. The
    maps move positions only, so the labels (vertex indices) need no change."""
    mats = jnp.asarray(np.asarray(maps, np.float32))  # (K, 2, 2)

    def one(key, obs, goal, flow):
        m = mats[jax.random.randint(jax.random.fold_in(key, 1), (), 0, mats.shape[0])]
        centre = jnp.mean(obs[:, :2], axis=0)
        return map_xy(obs, m, centre), map_xy(goal, m, centre), map_xy(flow, m, jnp.zeros(2))

    return _scenes_moved(batch, keys, one)


def device_arrays(batch: dict) -> dict:
    return {k: jnp.asarray(v) for k, v in batch.items() if k != "graph"}


def host_arrays(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if k != "graph"}
