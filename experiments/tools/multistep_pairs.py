"""The multi-step set's sub-goal pairs one by one (docs/models.md, "Folds of folded cloth"):
for each (sub-goal s-1 -> sub-goal s), with the start cloth before s = 0, a FlowNet's error on
all vertices, on the vertices that move more than 2 cm and on the rest, against zero flow; and
how far the moving vertices are from a rigid reflection in the plane (the procedural
generator's model of a fold: one residual per pair, fitted by an improper Kabsch in xy).

Usage: python experiments/tools/multistep_pairs.py STAGE_DIR [STAGE_DIR ...] [--goals DIR]
(STAGE_DIR: a bundle's or run's flownet/ or align_flownet/)
"""

import argparse
import os
import sys

import jax.numpy as jnp
import numpy as np

from ffan_jax.checkpoints import load_trained
from ffan_jax.data.goals import load_goal_set
from ffan_jax.data.loader import single_graph
from ffan_jax.sim.folds import flat_cloth_edges

MOVED = 0.02  # m: a vertex that moves more than this is on the folded part


def reflection_residual_mm(src: np.ndarray, dst: np.ndarray) -> float:
    """Mean distance (mm) of dst (M, 2) from the best reflection of src (M, 2) in the plane."""
    a, b = src - src.mean(0), dst - dst.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.diag([1.0, -np.sign(np.linalg.det(vt.T @ u.T))])  # det(R) = -1
    r = vt.T @ d @ u.T
    return float(1000.0 * np.linalg.norm(a @ r.T - b, axis=-1).mean())


def pairs(goals_dir: str):
    ms = load_goal_set(os.path.join(goals_dir, "multistep.npz"))
    for i, name in enumerate(ms.names):
        prev = ms.start[i]
        for s in range(int(ms.num_steps[i])):
            yield f"{name} step {s + 1}", np.asarray(prev, np.float32), ms.goals[i, s]
            prev = ms.goals[i, s]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stage_dirs", nargs="+")
    ap.add_argument("--goals", default="datasets/goals")
    args = ap.parse_args(argv)
    rows = list(pairs(args.goals))
    n = rows[0][1].shape[0]
    graph = single_graph(flat_cloth_edges(int(round(np.sqrt(n)))), n)
    for d in args.stage_dirs:
        stage = os.path.basename(os.path.normpath(d))
        if stage not in ("flownet", "align_flownet"):
            print(f"error: {d} is not a flownet/ or align_flownet/ directory", file=sys.stderr)
            return 1
        model, _ = load_trained(d, stage)
        print(d)
        print("  pair | error mm (moving / still) | zero flow mm | moving vertices | reflection mm")
        by_step: dict[str, list[tuple[float, float]]] = {}
        for name, obs, goal in rows:
            pred = np.asarray(model(graph, jnp.asarray(obs)[None], jnp.asarray(goal)[None])[0])
            true = goal - obs
            err = 1000.0 * np.linalg.norm(pred - true, axis=-1)
            mv = np.linalg.norm(true, axis=-1) > MOVED
            refl = reflection_residual_mm(obs[mv, :2], goal[mv, :2]) if mv.sum() >= 3 else np.nan
            zero = 1000.0 * np.linalg.norm(true, axis=-1).mean()
            print(
                f"  {name} | {err.mean():.2f} ({err[mv].mean():.1f} / {err[~mv].mean():.1f}) | "
                f"{zero:.2f} | {int(mv.sum())} | {refl:.1f}"
            )
            by_step.setdefault(name.rsplit(" ", 1)[-1], []).append((err.mean(), zero))
        for step, v in sorted(by_step.items()):
            e, z = np.asarray(v).mean(0)
            print(f"  mean of the {len(v)} step-{step} pairs | {e:.2f} | zero flow {z:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
