"""Dataset loading: fixed-shape batches with jraph graphs, and goal augmentation.

Every cloth in a dataset has the same N vertices and E mesh edges, so a batch of B clouds is one
`jraph.GraphsTuple` of B graphs with fixed shapes (B * N nodes, B * 2E directed edges): jit
compiles once. The last, short batch is padded by repeating samples with `mask` 0, or dropped.

`augment_goal` (pure JAX) rotates each goal about the vertical axis through its centroid and
translates it, then applies the labelling rule of `ffan_jax.data.symmetry` and recomputes the
flow and place labels from the relabelled goal.
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import jraph
import numpy as np

from ffan_jax.data.generate import SAMPLE_KEYS
from ffan_jax.data.shards import read_shard
from ffan_jax.data.symmetry import canonical_relabel
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.geometry import rotate_xy

__all__ = ["FoldDataset", "augment_goal", "batch_graph", "load_split", "single_graph"]


class FoldDataset:
    """All samples of one split, in memory (a 10k-sample set at 25 x 25 is about 230 MB)."""

    def __init__(
        self, arrays: dict[str, np.ndarray], edges: np.ndarray, grid: int, shards: list[str]
    ):
        self.arrays = arrays
        self.edges = edges
        self.grid = grid
        self.shards = shards

    def __len__(self) -> int:
        return len(self.arrays["obs"])

    def up_to_step(self, max_step: int) -> FoldDataset:
        """The samples whose observation is at most `max_step` actions into its episode (0: the
        flat cloth only), e.g. to train without the later, multi-layer states."""
        keep = self.arrays["step"] <= max_step
        if not keep.any():
            raise InputError(f"no samples at episode step <= {max_step}")
        return FoldDataset(
            {k: v[keep] for k, v in self.arrays.items()}, self.edges, self.grid, self.shards
        )

    @property
    def num_vertices(self) -> int:
        return self.arrays["obs"].shape[1]

    def batches(
        self,
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = True,
        start: int = 0,
    ) -> Iterator[dict]:
        """Fixed-shape batches for one epoch; `start` skips that many batches (for resuming)."""
        if batch_size < 1:
            raise InputError(f"batch_size must be >= 1, got {batch_size}")
        n = len(self)
        order = np.random.default_rng(seed).permutation(n) if shuffle else np.arange(n)
        nb = n // batch_size if drop_last else -(-n // batch_size)
        if nb == 0:
            raise InputError(f"{n} samples is fewer than one batch of {batch_size}")
        for b in range(start, nb):
            idx = order[b * batch_size : (b + 1) * batch_size]
            mask = np.ones(batch_size, np.float32)
            if len(idx) < batch_size:
                mask[len(idx) :] = 0.0
                idx = np.concatenate([idx, np.resize(idx, batch_size - len(idx))])
            batch = {k: self.arrays[k][idx] for k in SAMPLE_KEYS}
            batch["mask"] = mask
            batch["graph"] = batch_graph(batch["obs"], self.edges)
            yield batch


def load_split(data_dir: str, split: str, max_shards: int | None = None) -> FoldDataset:
    """Load every shard of a split (or the first `max_shards`, in name order); errors name the
    bad file."""
    cfg_path = os.path.join(data_dir, "config.json")
    if not os.path.exists(cfg_path):
        raise MissingFileError(
            f"no dataset at {data_dir} (missing config.json); run `ffan data generate`"
        )
    with open(cfg_path) as f:
        grid = int(json.load(f)["grid"])
    paths = sorted(glob.glob(os.path.join(data_dir, f"{split}-*.npz")))
    if not paths:
        raise MissingFileError(f"no {split} shards in {data_dir}")
    if max_shards is not None:
        if max_shards < 1:
            raise InputError(f"max_shards must be >= 1, got {max_shards}")
        paths = paths[:max_shards]
    parts, edges = [], None
    for p in paths:
        arrays, _ = read_shard(p, keys=(*SAMPLE_KEYS, "edges"))
        if edges is None:
            edges = arrays["edges"]
        elif not np.array_equal(edges, arrays["edges"]):
            raise InputError(f"shard {p} has a different mesh from {paths[0]}")
        parts.append(arrays)
    merged = {k: np.concatenate([a[k] for a in parts]) for k in SAMPLE_KEYS}
    return FoldDataset(merged, edges, grid, paths)


def batch_graph(nodes: np.ndarray, edges: np.ndarray) -> jraph.GraphsTuple:
    """B clouds (B, N, F) on one mesh (E, 2) -> a GraphsTuple of B graphs, edges both ways.

    Self-loops are not included; graph layers add them.
    """
    b, n = nodes.shape[:2]
    und = np.concatenate([edges, edges[:, ::-1]])  # (2E, 2) directed
    offs = (np.arange(b) * n)[:, None]  # (B, 1)
    senders = (und[None, :, 0] + offs).reshape(-1).astype(np.int32)  # (B * 2E,)
    receivers = (und[None, :, 1] + offs).reshape(-1).astype(np.int32)
    return jraph.GraphsTuple(
        nodes=np.asarray(nodes).reshape(b * n, -1),
        edges=None,
        senders=senders,
        receivers=receivers,
        n_node=np.full(b, n, np.int32),
        n_edge=np.full(b, len(und), np.int32),
        globals=None,
    )


def single_graph(edges: np.ndarray, n: int):
    """The jraph graph of one cloud of n nodes on the mesh `edges`, with no node features (the
    policy's graph argument)."""
    g = batch_graph(np.zeros((1, n, 3), np.float32), edges)
    return g._replace(
        nodes=None, senders=jnp.asarray(g.senders), receivers=jnp.asarray(g.receivers)
    )


def augment_goal(
    key: jax.Array,
    obs: jax.Array,
    goal: jax.Array,
    pick_vertex: jax.Array,
    grid: int,
    max_angle_deg: float = 180.0,
    max_translation: float = 0.02,
    relabel: bool = True,
    aligned_fraction: float = 0.0,
):
    """Rotate/translate one goal (N, 3) and relabel it; returns (goal, flow, place).

    With probability `aligned_fraction` the goal is only translated, not rotated, so that a
    model trained on rotated goals still sees the aligned pairs the policy's second pass gives
    it. place (2, 3) = relabelled goal at the pick vertices (NaN rows for inactive arms), i.e.
    pick + flow at the pick node. vmap over a batch.
    """
    k1, k2 = jax.random.split(key)
    theta = jnp.deg2rad(jax.random.uniform(k1, (), minval=-max_angle_deg, maxval=max_angle_deg))
    keep = jax.random.uniform(jax.random.fold_in(key, 2)) >= aligned_fraction
    theta = jnp.where(keep, theta, 0.0)
    t = jax.random.uniform(k2, (2,), minval=-max_translation, maxval=max_translation)
    g = rotate_xy(goal, theta, goal[:, :2].mean(0), t)
    if relabel:
        g, _, _ = canonical_relabel(obs, g, grid)
    flow = g - obs
    place = jnp.where((pick_vertex >= 0)[:, None], g[jnp.clip(pick_vertex, 0)], jnp.nan)
    return g, flow, place
