"""FlowNet validation on the task's own pairs: the committed goal sets.

The random-state validation split measures the training distribution. What the closed loop
needs is measured here, on the goal sets' (start, final goal) pairs with index-matched ground
truth, flow = goal - start:

- `aligned_flow_error_mm`: the flow error on the aligned set (the policy's second pass, which
  sets every place point), next to `aligned_zero_flow_mm`;
- `aligned_pick_flow_error_mm`: the same error at the goals' scripted pick vertices only, the
  place error of a policy that picks them (place = pick + flow), next to
  `aligned_pick_zero_flow_mm`;
- `hard_gt_aligned_flow_error_mm`: the hard set's goals moved back by their ground-truth
  rotation and translation, then the same error (equal to the aligned figure up to float
  rounding, since the hard goals are the aligned ones rotated; logged to show it);
- `hard_flow_error_mm`: the first pass on the hard set, against the goal relabelled by the
  grid-symmetry rule (the label rotated training uses), and `hard_zero_flow_mm`;
- `hard_ransac_within2_pct` and `hard_ransac_median_deg`: the rotation that RANSAC recovers
  from the first-pass flow, against the goal's, modulo 90 deg (the square cloth's symmetry);
- `multistep_flow_error_mm`, next to `multistep_zero_flow_mm`: the multi-step set's later
  sub-goals, each from the sub-goal before it (folds of an already folded cloth, 5 pairs in
  the committed set), when the set has any.

All at K = 1 (one FlowNet pass) unless `iterations` says otherwise.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.align.ransac import RansacConfig, ransac_align
from ffan_jax.data.goals import load_goal_set
from ffan_jax.data.loader import batch_graph
from ffan_jax.data.symmetry import canonical_relabel
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.geometry import rotate_xy

__all__ = ["GoalPairs", "angle_error_deg", "goal_pair_metrics", "load_goal_pairs", "pick_epe_mm"]

RANSAC = RansacConfig(hypotheses=4096, eps=0.01, in_plane=True)


class GoalPairs:
    """The aligned and hard sets' (start, final goal) pairs, with the hard set's labels."""

    def __init__(self, goals_dir: str = "datasets/goals"):
        aligned = load_goal_set(os.path.join(goals_dir, "aligned.npz"))
        hard = load_goal_set(os.path.join(goals_dir, "hard.npz"))
        self.grid = aligned.grid
        self.obs = np.asarray(aligned.start, np.float32)  # (G, N, 3)
        self.goal = np.asarray(aligned.final_goals, np.float32)
        self.pick_vertex = np.asarray(aligned.pick_vertex[:, 0])  # (G, 2), -1 off; one step each
        self.hard_obs = np.asarray(hard.start, np.float32)
        self.hard_goal = np.asarray(hard.final_goals, np.float32)
        self.hard_deg = np.asarray(hard.rotation_deg, np.float64)
        self.hard_translation = np.asarray(hard.translation, np.float32)
        relabel = jax.jit(jax.vmap(lambda o, g: canonical_relabel(o, g, self.grid)[0]))
        self.hard_label = np.asarray(relabel(self.hard_obs, self.hard_goal))
        # The multi-step set's folds of folded cloth: (sub-goal s-1, sub-goal s) for s >= 1.
        self.multi_obs = self.multi_goal = None
        path = os.path.join(goals_dir, "multistep.npz")
        if os.path.exists(path):
            ms = load_goal_set(path)
            pairs = [
                (ms.goals[i, s - 1], ms.goals[i, s])
                for i in range(len(ms.start))
                for s in range(1, int(ms.num_steps[i]))
            ]
            if pairs:
                self.multi_obs = np.asarray([p[0] for p in pairs], np.float32)
                self.multi_goal = np.asarray([p[1] for p in pairs], np.float32)
        self.hard_unrotated = np.stack(
            [
                _unrotate(g, d, t)
                for g, d, t in zip(
                    self.hard_goal, self.hard_deg, self.hard_translation, strict=True
                )
            ]
        )


def load_goal_pairs(goals_dir: str = "datasets/goals") -> GoalPairs:
    return GoalPairs(goals_dir)


def _unrotate(goal, deg, t):
    """Undo the goal sets' rotation about the centre (of the unrotated goal) and translation."""
    c = goal[:, :2].mean(0) - t  # the rotation keeps the centroid; the translation moves it
    moved = goal.copy()
    moved[:, :2] = goal[:, :2] - t
    return rotate_xy(moved, -np.deg2rad(deg), c)


def angle_error_deg(rotations, true_deg) -> np.ndarray:
    """Estimated rotations (G, 3, 3) against true angles (G,) in deg, modulo 90, in [-45, 45)."""
    r = np.asarray(rotations)
    est = np.degrees(np.arctan2(r[:, 1, 0], r[:, 0, 0]))
    return ((est - np.asarray(true_deg) + 45.0) % 90.0) - 45.0


def _batch_graph(count: int, n: int, edges):
    """The graph of `count` clouds of n vertices on one mesh, without node features."""
    graph = batch_graph(np.zeros((count, n, 3), np.float32), edges)
    return graph._replace(
        nodes=None, senders=jnp.asarray(graph.senders), receivers=jnp.asarray(graph.receivers)
    )


def _epe_mm(pred, flow) -> float:
    return float(1000.0 * np.mean(np.linalg.norm(np.asarray(pred) - flow, axis=-1)))


def pick_epe_mm(pred, flow, pick_vertex) -> np.ndarray:
    """(G,) mean end-point error in mm at each pair's active pick vertices (G, 2; -1 off)."""
    err = np.linalg.norm(np.asarray(pred) - flow, axis=-1)  # (G, N)
    on = pick_vertex >= 0
    at = np.take_along_axis(err, np.where(on, pick_vertex, 0), axis=1)  # (G, 2)
    return 1000.0 * (at * on).sum(1) / np.maximum(on.sum(1), 1)


def goal_pair_metrics(
    flow_fn: Callable, pairs: GoalPairs, edges: np.ndarray, seed: int = 0, ransac: bool = True
) -> dict:
    """flow_fn(graph, obs, goal) -> flow for a batch (B, N, 3) (a FlowNet, or K passes of one).
    Returns the module docstring's metrics."""
    g = len(pairs.obs)
    graph = _batch_graph(g, pairs.obs.shape[1], edges)
    aligned = np.asarray(flow_fn(graph, pairs.obs, pairs.goal))
    gt_aligned = np.asarray(flow_fn(graph, pairs.hard_obs, pairs.hard_unrotated))
    first = np.asarray(flow_fn(graph, pairs.hard_obs, pairs.hard_goal))
    flow = pairs.goal - pairs.obs
    hard_flow = pairs.hard_label - pairs.hard_obs
    out = {
        "aligned_flow_error_mm": _epe_mm(aligned, flow),
        "aligned_zero_flow_mm": _epe_mm(0.0, flow),
        "aligned_pick_flow_error_mm": float(pick_epe_mm(aligned, flow, pairs.pick_vertex).mean()),
        "aligned_pick_zero_flow_mm": float(pick_epe_mm(0.0 * flow, flow, pairs.pick_vertex).mean()),
        "hard_gt_aligned_flow_error_mm": _epe_mm(gt_aligned, pairs.hard_unrotated - pairs.hard_obs),
        "hard_flow_error_mm": _epe_mm(first, hard_flow),
        "hard_zero_flow_mm": _epe_mm(0.0, hard_flow),
    }
    if pairs.multi_obs is not None:
        mgraph = _batch_graph(len(pairs.multi_obs), pairs.multi_obs.shape[1], edges)
        mflow = pairs.multi_goal - pairs.multi_obs
        out["multistep_flow_error_mm"] = _epe_mm(
            flow_fn(mgraph, pairs.multi_obs, pairs.multi_goal), mflow
        )
        out["multistep_zero_flow_mm"] = _epe_mm(0.0, mflow)
    if ransac:
        keys = jax.random.split(jax.random.PRNGKey(seed), g)
        res = jax.vmap(lambda p, f, k: ransac_align(p, f, k, RANSAC))(
            jnp.asarray(pairs.hard_obs), jnp.asarray(first), keys
        )
        err = np.abs(angle_error_deg(res.rotation, pairs.hard_deg))
        out["hard_ransac_within2_pct"] = float(100.0 * np.mean(err <= 2.0))
        out["hard_ransac_median_deg"] = float(np.median(err))
    return out


def search_alignment_metrics(
    model, pairs: GoalPairs, edges, k: int, seed: int = 0, first_model=None, **policy
):
    """The policy's estimated alignment on the hard set (`estimate_alignment`; by default
    `first_pass="search"`, and `shape_rounds` etc. from `policy`): angle error modulo 90 deg with
    the FlowNet `model` (K = k), and `first_model` for the first pass when given (a bundle's
    align_flownet), one goal at a time. The keys name the first pass, with "_shape" when shape
    registration refines it."""
    from ffan_jax.policy import PolicyConfig, estimate_alignment

    policy = {"first_pass": "search", **policy}
    cfg = PolicyConfig(iterations=k, ransac=RANSAC, **policy)
    g1 = _batch_graph(1, pairs.obs.shape[1], edges)

    first = None if first_model is None else (lambda o, g: first_model(g1, o[None], g[None])[0])

    @jax.jit
    def one(obs, goal, key):
        return estimate_alignment(
            lambda o, g: model(g1, o[None], g[None])[0], obs, goal, key, cfg, first
        )

    rots = [
        np.asarray(one(jnp.asarray(o), jnp.asarray(g), jax.random.PRNGKey(seed + i)).rotation)
        for i, (o, g) in enumerate(zip(pairs.hard_obs, pairs.hard_goal, strict=True))
    ]
    err = np.abs(angle_error_deg(np.stack(rots), pairs.hard_deg))
    name = "hard_" + ("search" if cfg.first_pass == "search" else "ransac")
    name += "_shape" if cfg.shape_rounds else ""
    return {
        f"{name}_within2_pct": float(100.0 * np.mean(err <= 2.0)),
        f"{name}_median_deg": float(np.median(err)),
    }


def _align_dir(run_dir: str, choice: str | None) -> str | None:
    """'none' / None, 'auto' (RUN_DIR's sibling align_flownet/ if present) or a directory,
    which must exist."""
    if choice in (None, "none"):
        return None
    if choice == "auto":
        sibling = os.path.join(os.path.dirname(os.path.normpath(run_dir)), "align_flownet")
        return sibling if os.path.isdir(sibling) else None
    if not os.path.isdir(choice):
        raise MissingFileError(f"align_flownet {choice}: no such directory")
    return choice


def goal_set_flow_error(
    run_dir: str,
    ks: list[int],
    goals_dir: str = "datasets/goals",
    ransac: bool = True,
    search: bool = False,
    shape_rounds: int = 0,
    search_place: str = "centroid",
    align_dir: str | None = None,
    flow_average: str = "none",
) -> list[dict]:
    """A trained FlowNet stage (a run's or a bundle's `flownet/`) on the goal sets' pairs, one
    row per K of Alg. 1 (`ffan flow-eval`); `search` adds the rotation search's alignment and
    `shape_rounds` > 0 the shape-refined alignment of each first pass asked for; the search
    puts its candidates by `search_place` (`PolicyConfig.search_place`). `align_dir`: an
    align_flownet stage for the alignment's first pass (as a bundle that has one runs it), or
    "auto" (`run_dir`'s sibling align_flownet/ when there is one), or "none" / None; the flow
    errors are always `run_dir`'s. `flow_average`: each pass of Alg. 1 averaged
    over `FLOW_AVERAGES[flow_average]` (`PolicyConfig.flow_average`) for the flow errors and
    the flow's RANSAC."""
    from ffan_jax.checkpoints import load_trained
    from ffan_jax.policy import FLOW_AVERAGES, flow_averaged, iterative_flow
    from ffan_jax.sim.folds import flat_cloth_edges

    if flow_average not in FLOW_AVERAGES:
        raise InputError(
            f"unknown flow_average {flow_average!r}; choose from {tuple(FLOW_AVERAGES)}"
        )

    align_dir = _align_dir(run_dir, align_dir)
    model, cfg = load_trained(run_dir, "flownet")
    first = load_trained(align_dir, "align_flownet")[0] if align_dir else None
    pairs = load_goal_pairs(goals_dir)
    edges = flat_cloth_edges(pairs.grid)
    maps = FLOW_AVERAGES[flow_average]
    rows = []
    for k in ks:

        def fn(g, o, gl, k=k):
            def one(a, b):
                return flow_averaged(lambda x, y: model(g, x, y), a, b, maps)

            return iterative_flow(one, o, gl, k)

        fn = jax.jit(fn)
        row = {
            "iterations": k,
            "flow_average": flow_average,
            "align_flownet": align_dir,
            **goal_pair_metrics(fn, pairs, edges, ransac=ransac),
        }
        if search:
            row.update(
                search_alignment_metrics(
                    model, pairs, edges, k, first_model=first, search_place=search_place
                )
            )
        if shape_rounds:
            passes = (["flow"] if ransac else []) + (["search"] if search else [])
            for fp in passes:
                row.update(
                    search_alignment_metrics(
                        model,
                        pairs,
                        edges,
                        k,
                        first_model=first,
                        first_pass=fp,
                        shape_rounds=shape_rounds,
                        search_place=search_place,
                    )
                )
        rows.append(row)
    return rows
