"""Closed-loop evaluation: run a policy against a goal set in the simulator and score it.

For every goal: reset to its start state, then for each sub-goal observe the cloth, ask the
policy for one action and execute it. The final cloth is scored against the final goal by both
metrics of `ffan_jax.eval.metrics` (particle distance and the alignment-invariant distance).

Goals advance in lockstep: at each step one jitted policy call (`lax.map` over scenes) serves
every goal still running, and the simulator work of that step is spread over a pool of worker
processes (one `ClothSim` each), so all local cores are used.

An action that cannot be executed is recorded, never hidden: `noop` (the policy dropped both
arms), `invalid` (the simulator rejected it, with the reason) or `diverged` (the physics blew
up; the cloth keeps its state from before the action).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.data.goals import GOAL_SETS, GoalSet, load_goal_set, subset
from ffan_jax.data.loader import batch_graph
from ffan_jax.eval.metrics import aligned_distance, particle_distance

__all__ = [
    "METHODS",
    "EvalResult",
    "bundled_policy",
    "evaluate",
    "load_policy",
    "merge_results",
    "write_results",
]

# ffan: estimated correspondence; ffan-gt: RANSAC on ground-truth correspondence;
# ffan-noalign: no alignment step (the paper's aligned-goal setting, Table I);
# ffan-gtflow: an oracle FlowNet, the index-matched goal - obs, with the trained PickNet: the
# bound on what a better FlowNet can give;
# ffn: the FabricFlowNet baseline on depth images (its own checkpoint).
METHODS = ("ffan", "ffan-gt", "ffan-noalign", "ffan-gtflow", "ffn")


# ---------------------------------------------------------------------------- policy loading
BUNDLED_POLICY_FIELDS = frozenset(
    {
        "iterations",
        "min_action",
        "min_pick_separation",
        "first_pass",
        "search_angles",
        "search_refine",
        "search_hypotheses",
        "search_score",
        "search_top",
        "search_place",
        "shape_rounds",
        "shape_max_deg",
        "shape_sigma",
        "shape_static",
        "shape_guard",
        "keep_identity",
        "identity_tolerance",
        "turns",
        "flow_average",
        "pick_average",
        "pick_combine",
    }
)


def bundled_policy(ckpt_dir: str) -> dict:
    """The `PolicyConfig` fields of CKPT/policy.json ({} without one; its "_" notes left out).
    Raises ValueError on a field PolicyConfig has not, or an unknown `flow_average` or
    `pick_average`."""
    from ffan_jax.policy import FLOW_AVERAGES

    path = os.path.join(ckpt_dir, "policy.json")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        bundled = {k: v for k, v in json.load(f).items() if not k.startswith("_")}
    unknown = set(bundled) - BUNDLED_POLICY_FIELDS
    if unknown:
        raise ValueError(f"{path}: unknown policy fields {sorted(unknown)}")
    for field in ("flow_average", "pick_average"):
        if bundled.get(field, "none") not in FLOW_AVERAGES:
            raise ValueError(f"{path}: unknown {field} {bundled[field]!r}")
    return bundled


def load_policy(ckpt_dir: str, method: str = "ffan", **overrides):
    """Load a trained FFAN from CKPT/{flownet,picknet} (and CKPT/align_flownet, the
    alignment's FlowNet, when the bundle has one) and build its policy.

    Returns (policy, params, info): policy(params, obs, goal, graph, key) -> Action (not yet
    jitted), and info with the policy config and the checkpoint steps. overrides go to
    PolicyConfig (e.g. iterations=1).
    """
    from flax import nnx

    from ffan_jax.align.ransac import RansacConfig
    from ffan_jax.policy import PolicyConfig, make_policy
    from ffan_jax.train.trainer import load_trained

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {list(METHODS)}")
    if not os.path.isdir(ckpt_dir):
        raise FileNotFoundError(f"checkpoint directory {ckpt_dir} not found")
    if method == "ffn":
        return _load_ffn_policy(ckpt_dir, **overrides)
    flownet, fcfg = load_trained(os.path.join(ckpt_dir, "flownet"), "flownet")
    picknets, pcfg = load_trained(os.path.join(ckpt_dir, "picknet"), "picknet")
    if pcfg.get("flownet", {}).get("model") != fcfg["flownet"]["model"]:
        raise ValueError(
            f"{ckpt_dir}: the PickNet was trained with a different FlowNet config "
            f"({pcfg.get('flownet', {}).get('model')} vs {fcfg['flownet']['model']})"
        )
    # A checkpoint may carry the policy settings validated for it (e.g. K, chosen on the
    # validation flow error as the paper does); explicit overrides win.
    bundled = bundled_policy(ckpt_dir)
    overrides = {**bundled, **overrides}
    ransac = overrides.pop("ransac", RansacConfig(in_plane=True))
    cfg = PolicyConfig(
        align=method not in ("ffan-noalign", "ffan-gtflow"),
        correspondence="gt" if method == "ffan-gt" else "estimated",
        flow="gt" if method == "ffan-gtflow" else "predicted",
        gaussian_sigma=pcfg["picknet"]["gaussian_sigma"],
        ransac=ransac,
        **overrides,
    )
    fgd, fparams = nnx.split(flownet)
    pgd, pparams = nnx.split(picknets)
    graphdefs, params = {"flownet": fgd, "picknet": pgd}, {"flownet": fparams, "picknet": pparams}
    align_dir = os.path.join(ckpt_dir, "align_flownet")
    if os.path.isdir(align_dir):  # the alignment's own FlowNet (`make_policy`)
        align_net, _ = load_trained(align_dir, "align_flownet")
        graphdefs["align_flownet"], params["align_flownet"] = nnx.split(align_net)
    policy = make_policy(graphdefs, cfg)
    info = {
        "ckpt": ckpt_dir,
        "method": method,
        "policy": dataclasses.asdict(cfg),
        "flownet_config": fcfg["flownet"]["model"],
        "picknet_config": pcfg["picknet"]["model"],
        "grid": fcfg["data"]["grid"],
        "align_flownet": "align_flownet" in params,
    }
    return policy, params, info


def _load_ffn_policy(ckpt_dir: str, **overrides):
    """The FFN baseline from CKPT/{ffn_flownet,ffn_picknet}; FFAN-only overrides are ignored."""
    from flax import nnx

    from ffan_jax.ffn_policy import FFNPolicyConfig, make_ffn_policy
    from ffan_jax.train.ffn import camera_for
    from ffan_jax.train.trainer import load_trained

    if not os.path.isdir(os.path.join(ckpt_dir, "ffn_flownet")):
        raise FileNotFoundError(
            f"{ckpt_dir} holds no FFN checkpoint (missing ffn_flownet/); FFN checkpoints come "
            "from `ffan train --config ffn` (`make train-ffn`)"
        )
    flownet, fcfg = load_trained(os.path.join(ckpt_dir, "ffn_flownet"), "ffn_flownet")
    picknets, pcfg = load_trained(os.path.join(ckpt_dir, "ffn_picknet"), "ffn_picknet")
    if pcfg.get("ffn_flownet", {}).get("model") != fcfg["ffn_flownet"]["model"]:
        raise ValueError(f"{ckpt_dir}: the FFN PickNet was trained with a different FlowNet config")
    keep = {k: overrides[k] for k in ("min_action", "min_pick_separation") if k in overrides}
    cfg = FFNPolicyConfig(
        camera=camera_for(fcfg),
        gaussian_sigma_px=pcfg["ffn_picknet"]["gaussian_sigma_px"],
        **keep,
    )
    fgd, fparams = nnx.split(flownet)
    pgd, pparams = nnx.split(picknets)
    policy = make_ffn_policy({"flownet": fgd, "picknet": pgd}, cfg)
    info = {
        "ckpt": ckpt_dir,
        "method": "ffn",
        "policy": dataclasses.asdict(cfg),
        "flownet_config": fcfg["ffn_flownet"]["model"],
        "picknet_config": pcfg["ffn_picknet"]["model"],
        "grid": fcfg["data"]["grid"],
    }
    return policy, {"flownet": fparams, "picknet": pparams}, info


def single_graph(edges: np.ndarray, n: int):
    """The jraph graph of one cloud of n nodes on the mesh `edges`, with no node features."""
    g = batch_graph(np.zeros((1, n, 3), np.float32), edges)
    return g._replace(
        nodes=None, senders=jnp.asarray(g.senders), receivers=jnp.asarray(g.receivers)
    )


# ---------------------------------------------------------------------------- simulator workers
_SIM = None


def _sim_worker_init(grid: int) -> None:
    global _SIM
    from ffan_jax.sim.cloth import ClothConfig, ClothSim

    _SIM = ClothSim(ClothConfig(grid=grid))


def _sim_step(task):
    """(state or start positions, pick, place) -> (state, positions, status, reason)."""
    from ffan_jax.sim.cloth import SimulationDiverged

    state, start, pick, place = task
    sim = _SIM
    if state is None:
        sim.reset(start)
    else:
        sim.set_state(state)
    if pick is None:
        return sim.get_state(), sim.positions(), "noop", ""
    before = sim.get_state()
    w = sim.cfg.workspace
    place = place.copy()
    place[:, :2] = np.clip(place[:, :2], -w, w)  # a place off the table lands at its edge
    try:
        sim.pick_and_place(pick, place)
        status, reason = "ok", ""
    except SimulationDiverged as e:
        sim.set_state(before)
        status, reason = "diverged", str(e)
    except ValueError as e:
        sim.set_state(before)
        status, reason = "invalid", str(e)
    return sim.get_state(), sim.positions(), status, reason


class _InlinePool:
    """The pool interface on the calling process (workers=1)."""

    def __init__(self, grid):
        _sim_worker_init(grid)

    def map(self, fn, tasks):
        return [fn(t) for t in tasks]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


# ---------------------------------------------------------------------------- evaluation
@dataclasses.dataclass
class EvalResult:
    set_name: str
    rows: list[dict]  # one per goal
    summary: dict
    achieved: np.ndarray  # (G, N, 3) final cloth
    goals: GoalSet


def _stats(x) -> dict:
    x = np.asarray(x, np.float64)
    return {
        "mean": float(x.mean()),
        "std": float(x.std()),
        "median": float(np.median(x)),
        "min": float(x.min()),
        "max": float(x.max()),
    }


def evaluate(
    set_name: str,
    ckpt_dir: str,
    method: str = "ffan",
    *,
    goals_dir: str = "datasets/goals",
    workers: int | None = None,
    limit: int | None = None,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    policy_overrides: dict | None = None,
    shard_index: int = 0,
    num_shards: int = 1,
) -> EvalResult:
    """Run `method` from the checkpoint at `ckpt_dir` on one goal set (see module docstring).

    progress(n) is called with the number of goal-steps finished after each step.
    shard_index / num_shards: evaluate only goals g with g % num_shards == shard_index (of the
    first `limit`), for splitting a set across machines; `merge_results` joins the parts.
    """
    if set_name not in GOAL_SETS:
        raise ValueError(f"unknown goal set {set_name!r}; choose from {list(GOAL_SETS)}")
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise ValueError(f"need 0 <= shard-index < num-shards, got {shard_index}/{num_shards}")
    gs = load_goal_set(os.path.join(goals_dir, f"{set_name}.npz"))
    total = len(gs.names) if limit is None else min(limit, len(gs.names))
    goal_ids = np.arange(total)[shard_index::num_shards]
    all_steps = gs.num_steps[:total]  # the whole set's, so a shard draws the whole run's keys
    gs = subset(gs, goal_ids)
    policy, params, info = load_policy(ckpt_dir, method, **(policy_overrides or {}))
    if info["grid"] != gs.grid:
        raise ValueError(
            f"checkpoint {ckpt_dir} was trained on a {info['grid']}x{info['grid']} cloth but "
            f"goal set {set_name} is {gs.grid}x{gs.grid}"
        )
    g_count = len(gs.names)
    if g_count < 1:
        raise ValueError("no goals to evaluate (limit < 1, or more shards than goals)")
    n = gs.start.shape[1]
    from ffan_jax.sim.cloth import ClothConfig, ClothSim

    mesh_sim = ClothSim(ClothConfig(grid=gs.grid))  # only for the mesh the networks run on
    edges = mesh_sim.edges
    mesh_sim.close()
    graph = single_graph(edges, n)
    # lax.map, not vmap, over the goals of a step: on a CPU one scene's attention fits in cache
    # and a vmapped batch does not (`ffan bench policy`: 16 scenes in 734 ms vmapped, 591 mapped).
    batched = jax.jit(
        lambda params, obs, goal, graph, keys: jax.lax.map(
            lambda a: policy(params, a[0], a[1], graph, a[2]), (obs, goal, keys)
        )
    )

    workers = workers or os.cpu_count() or 1
    workers = max(1, min(workers, g_count))
    states = [None] * g_count
    positions = gs.start[:g_count].astype(np.float64)
    steps_taken = np.zeros(g_count, np.int32)
    log = [[] for _ in range(g_count)]
    policy_seconds = 0.0
    sim_seconds = 0.0
    key = jax.random.key(seed)
    if workers == 1:
        pool_cm = _InlinePool(gs.grid)
    else:
        pool_cm = mp.get_context("spawn").Pool(workers, _sim_worker_init, (gs.grid,))
    with pool_cm as pool:
        for s in range(int(gs.num_steps[:g_count].max())):
            live = np.flatnonzero(gs.num_steps[:g_count] > s)
            obs = positions[live].astype(np.float32)
            goal = gs.goals[live, s].astype(np.float32)
            # A goal's key is the one it gets in an unsharded run: shards give the same result.
            full_live = np.flatnonzero(all_steps > s)
            keys = jax.random.split(jax.random.fold_in(key, s), len(full_live))
            keys = keys[np.searchsorted(full_live, goal_ids[live])]
            t0 = time.perf_counter()
            act = jax.device_get(batched(params, obs, goal, graph, keys))
            policy_seconds += time.perf_counter() - t0
            tasks = []
            for j, g in enumerate(live):
                arms = act.arms[j]
                if arms.any():
                    tasks.append((states[g], positions[g], act.pick[j], act.place[j]))
                else:
                    tasks.append((states[g], positions[g], None, None))
            t0 = time.perf_counter()
            out = pool.map(_sim_step, tasks)
            sim_seconds += time.perf_counter() - t0
            for j, g in enumerate(live):
                states[g], positions[g], status, reason = out[j]
                steps_taken[g] += 1
                rot = act.rotation[j]
                log[g].append(
                    {
                        "status": status,
                        "reason": reason,
                        "arms": int(act.arms[j].sum()),
                        "rotation_deg": float(np.degrees(np.arctan2(rot[1, 0], rot[0, 0]))),
                        "inliers": int(act.inliers[j]),
                    }
                )
            if progress is not None:
                progress(len(live))

    finals = gs.final_goals[:g_count]
    rows = []
    for g in range(g_count):
        pd = float(particle_distance(positions[g], finals[g]))
        ad = float(aligned_distance(positions[g], finals[g], gs.grid))
        # The same metrics with no action at all: what the policy must beat.
        start = gs.start[g].astype(np.float64)
        pd0 = float(particle_distance(start, finals[g]))
        ad0 = float(aligned_distance(start, finals[g], gs.grid))
        statuses = [e["status"] for e in log[g]]
        rows.append(
            {
                "goal": str(gs.names[g]),
                "goal_index": int(goal_ids[g]),
                "steps": int(steps_taken[g]),
                "particle_mm": pd,
                "aligned_mm": ad,
                "no_action_particle_mm": pd0,
                "no_action_aligned_mm": ad0,
                "goal_rotation_deg": float(gs.rotation_deg[g]),
                "est_rotation_deg": log[g][0]["rotation_deg"],
                "inliers": log[g][0]["inliers"],
                "arms": ";".join(str(e["arms"]) for e in log[g]),
                "status": ";".join(statuses),
                "reason": " | ".join(e["reason"] for e in log[g] if e["reason"]),
            }
        )
    summary = {
        "set": set_name,
        "method": method,
        **_row_stats(rows),
        "shard": [shard_index, num_shards],
        "policy_seconds": policy_seconds,
        "sim_seconds": sim_seconds,
        "workers": workers,
        "seed": seed,
        **info,
    }
    return EvalResult(set_name, rows, summary, positions, gs)


def _row_stats(rows: list[dict]) -> dict:
    return {
        "goals": len(rows),
        "particle_mm": _stats([float(r["particle_mm"]) for r in rows]),
        "aligned_mm": _stats([float(r["aligned_mm"]) for r in rows]),
        "no_action_particle_mm": _stats([float(r["no_action_particle_mm"]) for r in rows]),
        "no_action_aligned_mm": _stats([float(r["no_action_aligned_mm"]) for r in rows]),
        "failed_actions": sum(s != "ok" for r in rows for s in str(r["status"]).split(";")),
    }


# ---------------------------------------------------------------------------- outputs
def write_results(res: EvalResult, out_dir: str, figure_goals: int = 6) -> dict:
    """Write OUT/goals.csv, OUT/summary.json and OUT/goals.png; returns their paths."""
    os.makedirs(out_dir, exist_ok=True)
    csv_path = os.path.join(out_dir, "goals.csv")
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(res.rows[0]))
        w.writeheader()
        w.writerows(res.rows)
    json_path = os.path.join(out_dir, "summary.json")
    with open(json_path, "w") as f:
        json.dump(res.summary, f, indent=1, sort_keys=True)
    png_path = os.path.join(out_dir, "goals.png")
    plot_goal_grid(res, png_path, figure_goals)
    np.savez_compressed(os.path.join(out_dir, "achieved.npz"), achieved=res.achieved)
    return {"csv": csv_path, "summary": json_path, "figure": png_path}


def merge_results(parts: list[str], out_dir: str, goals_dir: str = "datasets/goals") -> dict:
    """Join the OUT directories of one set and method evaluated in shards (`--shard-index`)
    into one: rows in goal order, the summary recomputed over all of them, a new figure."""
    import csv

    if not parts:
        raise ValueError("no shard directories to merge")
    rows, achieved, summaries = [], [], []
    for d in parts:
        for name in ("goals.csv", "summary.json", "achieved.npz"):
            if not os.path.exists(os.path.join(d, name)):
                raise FileNotFoundError(f"{d} is not an evaluation output (missing {name})")
        with open(os.path.join(d, "summary.json")) as f:
            summaries.append(json.load(f))
        with open(os.path.join(d, "goals.csv")) as f:
            part = list(csv.DictReader(f))
        ach = np.load(os.path.join(d, "achieved.npz"))["achieved"]
        if len(ach) != len(part):
            raise ValueError(f"{d}: goals.csv and achieved.npz disagree on the goal count")
        rows += part
        achieved += list(ach)
    keys = {(s["set"], s["method"], s["ckpt"], s["shard"][1]) for s in summaries}
    if len(keys) != 1:
        raise ValueError(f"shards come from different evaluations: {sorted(keys)}")
    n_shards = summaries[0]["shard"][1]
    have = sorted(s["shard"][0] for s in summaries)
    if have != list(range(n_shards)):
        raise ValueError(f"need shards 0..{n_shards - 1} exactly once, got {have}")
    idx = [int(r["goal_index"]) for r in rows]
    if len(set(idx)) != len(idx):
        raise ValueError("shards overlap: a goal appears twice")
    order = np.argsort(idx)
    rows = [rows[i] for i in order]
    for r in rows:  # CSV strings back to numbers
        for k in ("particle_mm", "aligned_mm", "no_action_particle_mm", "no_action_aligned_mm"):
            r[k] = float(r[k])
    summary = {
        **summaries[0],
        **_row_stats(rows),
        "shard": [None, summaries[0]["shard"][1]],
        "merged_from": list(parts),
        "policy_seconds": sum(s["policy_seconds"] for s in summaries),
        "sim_seconds": sum(s["sim_seconds"] for s in summaries),
    }
    gs = subset(load_goal_set(os.path.join(goals_dir, f"{summary['set']}.npz")), np.sort(idx))
    res = EvalResult(summary["set"], rows, summary, np.stack([achieved[i] for i in order]), gs)
    return write_results(res, out_dir)


def plot_goal_grid(res: EvalResult, path: str, count: int = 6) -> None:
    """Goal (aligned onto the result by the metric's planar fit) against achieved, top-down."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ffan_jax.eval.metrics import _apply_planar, grid_symmetries, planar_kabsch

    g_count = len(res.rows)
    pick = np.linspace(0, g_count - 1, min(count, g_count)).round().astype(int)
    fig, axes = plt.subplots(2, len(pick), figsize=(2.4 * len(pick), 5.0), squeeze=False)
    perms = grid_symmetries(res.goals.grid)
    for c, g in enumerate(pick):
        a = res.achieved[g]
        goal = res.goals.final_goals[g].astype(np.float64)
        best = None
        for perm in perms:  # the symmetry and planar motion the aligned metric uses
            gp = goal[perm]
            th, t = planar_kabsch(jnp.asarray(gp), jnp.asarray(a))
            moved = np.asarray(_apply_planar(th, t, jnp.asarray(gp)))
            err = np.linalg.norm(moved - a, axis=1).mean()
            if best is None or err < best[0]:
                best = (err, moved)
        for r, (pts, title) in enumerate(((best[1], "goal (aligned)"), (a, "achieved"))):
            ax = axes[r, c]
            draw_cloth(ax, pts, 0.25, 3)
            if r == 0:
                ax.set_title(f"{res.rows[g]['goal'][:22]}\n{title}", fontsize=7)
            else:
                ax.set_title(f"{title}: {res.rows[g]['aligned_mm']:.1f} mm", fontsize=7)
    fig.suptitle(f"{res.summary['method']} on {res.set_name} (colour: height 0-2 cm)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_cloth(ax, pts: np.ndarray, half_width: float, size: float) -> None:
    """Top-down scatter of a cloth (N, 3), coloured by height 0-2 cm, in a square frame."""
    ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=size, cmap="viridis", vmin=0, vmax=0.02)
    ax.set_aspect("equal")
    ax.set_xlim(-half_width, half_width)
    ax.set_ylim(-half_width, half_width)
    ax.set_xticks([])
    ax.set_yticks([])


def format_table(summaries: list[dict]) -> str:
    """A plain-text table of evaluation summaries."""
    head = (
        f"{'set':<10} {'method':<13} {'goals':>5} {'particle mm':>19} {'aligned mm':>19} "
        f"{'failed':>6}"
    )
    lines = [head, "-" * len(head)]

    def row(name, method, goals, pm, am, failed):
        return (
            f"{name:<10} {method:<13} {goals:>5} "
            f"{pm['mean']:>8.2f} +- {pm['std']:>6.2f} {am['mean']:>8.2f} +- {am['std']:>6.2f} "
            f"{failed:>6}"
        )

    seen = set()
    for s in summaries:
        if s["set"] not in seen and "no_action_particle_mm" in s:  # the reference, once per set
            seen.add(s["set"])
            lines.append(
                row(
                    s["set"],
                    "(no action)",
                    s["goals"],
                    s["no_action_particle_mm"],
                    s["no_action_aligned_mm"],
                    "",
                )
            )
        lines.append(
            row(
                s["set"],
                s["method"],
                s["goals"],
                s["particle_mm"],
                s["aligned_mm"],
                s["failed_actions"],
            )
        )
    return "\n".join(lines)
