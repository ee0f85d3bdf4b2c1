"""Evaluation outputs: the per-goal rows and their summary, written, merged and drawn.

- `EvalResult`, `row_stats`: what `ffan_jax.eval.closed_loop.evaluate` returns and its summary
  statistics;
- `write_results`: OUT/goals.csv, OUT/summary.json, OUT/achieved.npz and the figure OUT/goals.png;
- `merge_results`: one set and method evaluated in shards, joined;
- `format_table`: the plain-text table `ffan eval` prints;
- `plot_goal_grid`, `draw_cloth`: the figures (goals aligned by the metric's own fit,
  `ffan_jax.eval.metrics.aligned_goal`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os

import numpy as np

from ffan_jax.data.goals import GoalSet, load_goal_set, subset
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.eval.metrics import aligned_goal

__all__ = [
    "EvalResult",
    "draw_cloth",
    "format_table",
    "merge_results",
    "merge_shard_dirs",
    "plot_goal_grid",
    "row_stats",
    "write_results",
]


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


def row_stats(rows: list[dict]) -> dict:
    """The summary statistics of per-goal rows (both metrics, the no-action reference, the
    failed actions)."""
    return {
        "goals": len(rows),
        "particle_mm": _stats([float(r["particle_mm"]) for r in rows]),
        "aligned_mm": _stats([float(r["aligned_mm"]) for r in rows]),
        "no_action_particle_mm": _stats([float(r["no_action_particle_mm"]) for r in rows]),
        "no_action_aligned_mm": _stats([float(r["no_action_aligned_mm"]) for r in rows]),
        "failed_actions": sum(s != "ok" for r in rows for s in str(r["status"]).split(";")),
    }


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
    if not parts:
        raise InputError("no shard directories to merge")
    rows, achieved, summaries = [], [], []
    for d in parts:
        for name in ("goals.csv", "summary.json", "achieved.npz"):
            if not os.path.exists(os.path.join(d, name)):
                raise MissingFileError(f"{d} is not an evaluation output (missing {name})")
        with open(os.path.join(d, "summary.json")) as f:
            summaries.append(json.load(f))
        with open(os.path.join(d, "goals.csv")) as f:
            part = list(csv.DictReader(f))
        ach = np.load(os.path.join(d, "achieved.npz"))["achieved"]
        if len(ach) != len(part):
            raise InputError(f"{d}: goals.csv and achieved.npz disagree on the goal count")
        rows += part
        achieved += list(ach)
    keys = {(s["set"], s["method"], s["ckpt"], s["shard"][1]) for s in summaries}
    if len(keys) != 1:
        raise InputError(f"shards come from different evaluations: {sorted(keys)}")
    n_shards = summaries[0]["shard"][1]
    have = sorted(s["shard"][0] for s in summaries)
    if have != list(range(n_shards)):
        raise InputError(f"need shards 0..{n_shards - 1} exactly once, got {have}")
    idx = [int(r["goal_index"]) for r in rows]
    if len(set(idx)) != len(idx):
        raise InputError("shards overlap: a goal appears twice")
    order = np.argsort(idx)
    rows = [rows[i] for i in order]
    for r in rows:  # CSV strings back to numbers
        for k in ("particle_mm", "aligned_mm", "no_action_particle_mm", "no_action_aligned_mm"):
            r[k] = float(r[k])
    summary = {
        **summaries[0],
        **row_stats(rows),
        "shard": [None, summaries[0]["shard"][1]],
        "merged_from": list(parts),
        "policy_seconds": sum(s["policy_seconds"] for s in summaries),
        "sim_seconds": sum(s["sim_seconds"] for s in summaries),
    }
    if "camera_border_px" in summaries[0]:  # each shard names its own goals
        summary["camera_border_px"] = {
            side: {k: v for s in summaries for k, v in s["camera_border_px"][side].items()}
            for side in ("goals", "observations")
        }
    gs = subset(load_goal_set(os.path.join(goals_dir, f"{summary['set']}.npz")), np.sort(idx))
    res = EvalResult(summary["set"], rows, summary, np.stack([achieved[i] for i in order]), gs)
    return write_results(res, out_dir)


def plot_goal_grid(res: EvalResult, path: str, count: int = 6) -> None:
    """Goal (aligned onto the result by the metric's planar fit) against achieved, top-down."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g_count = len(res.rows)
    pick = np.linspace(0, g_count - 1, min(count, g_count)).round().astype(int)
    fig, axes = plt.subplots(2, len(pick), figsize=(2.4 * len(pick), 5.0), squeeze=False)
    for c, g in enumerate(pick):
        a = res.achieved[g]
        # The goal relabelled and moved as the aligned metric compares it.
        moved = np.asarray(aligned_goal(a, res.goals.final_goals[g], res.goals.grid))
        for r, (pts, title) in enumerate(((moved, "goal (aligned)"), (a, "achieved"))):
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


def merge_shard_dirs(dirs: list[str], goals_dir: str = "datasets/goals") -> list[dict]:
    """`ffan eval-merge`: each OUT/SET-METHOD's shard-*-of-* parts joined into it
    (`merge_results`); returns the merged summaries."""
    import glob

    summaries = []
    for d in dirs:
        parts = sorted(glob.glob(os.path.join(d, "shard-*-of-*")))
        if not parts:
            raise MissingFileError(f"no shard-*-of-* parts under {d}")
        paths = merge_results(parts, d, goals_dir)
        with open(paths["summary"]) as f:
            summaries.append(json.load(f))
    return summaries
