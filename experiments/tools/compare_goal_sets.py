"""How far two builds of the goal sets lie apart: for each set, the per-goal mean vertex
distance between the final goals (median and max over goals, in mm) and the largest single
vertex distance. Used for docs/simulator.md's figures on the rebuild after the state fix:

    mkdir -p /tmp/goals_old
    for s in aligned hard multistep; do
      git show eec803e:datasets/goals/$s.npz > /tmp/goals_old/$s.npz
    done
    python experiments/tools/compare_goal_sets.py /tmp/goals_old datasets/goals

Usage: python experiments/tools/compare_goal_sets.py DIR_A DIR_B [--sets aligned,hard,multistep]
"""

import argparse
import json
import os

import numpy as np

from ffan_jax.data.goals import load_goal_set


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--sets", default="aligned,hard,multistep")
    args = ap.parse_args()
    for name in args.sets.split(","):
        a = load_goal_set(os.path.join(args.a, f"{name}.npz"))
        b = load_goal_set(os.path.join(args.b, f"{name}.npz"))
        if a.final_goals.shape != b.final_goals.shape or list(a.names) != list(b.names):
            raise SystemExit(f"{name}: the two builds hold different goals")
        d = np.linalg.norm(a.final_goals - b.final_goals, axis=-1) * 1000.0  # (G, N) mm
        per_goal = d.mean(axis=1)
        print(
            json.dumps(
                {
                    "set": name,
                    "goals": len(per_goal),
                    "per_goal_mean_mm_median": round(float(np.median(per_goal)), 3),
                    "per_goal_mean_mm_max": round(float(per_goal.max()), 3),
                    "max_vertex_mm": round(float(d.max()), 2),
                }
            )
        )


if __name__ == "__main__":
    main()
