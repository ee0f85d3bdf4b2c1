"""What place = pick + flow can reach on a goal set: each goal's scripted action replayed in the
simulator from its start, and the same picks placed by the ground-truth flow instead (place =
pick + (goal - start) at the picked vertex, as FFAN places with a perfect FlowNet), with the
aligned distance (mm) of each result to the goal.

Where the two differ, the cloth did not end where the gripper let go: the goal is not one that
placing each grasp at its own final position reproduces, whatever the FlowNet. One simulator
process; about 2 s per goal.

Usage: python experiments/tools/place_ceiling.py [--goals DIR] [--family PREFIX]
"""

import argparse
import json
import os

import numpy as np

from ffan_jax.data.goals import load_goal_set
from ffan_jax.eval.metrics import aligned_distance
from ffan_jax.sim.cloth import ClothConfig, ClothSim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--family", default="", help="only the goals whose name starts with this")
    args = ap.parse_args()
    gs = load_goal_set(os.path.join(args.goals, "aligned.npz"))
    sim = ClothSim(ClothConfig(grid=gs.grid))
    rows = []
    for g, name in enumerate(gs.names):
        if not str(name).startswith(args.family) or gs.num_steps[g] != 1:
            continue
        goal, pick, place, pv = gs.goals[g, 0], gs.pick[g, 0], gs.place[g, 0], gs.pick_vertex[g, 0]
        on = pv >= 0
        flow_place = pick.copy()
        flow_place[on] = goal[pv[on]]  # pick + (goal - start) at the picked vertex
        errs = []
        for target in (place, flow_place):
            sim.reset(gs.start[g])
            sim.pick_and_place(pick, target)
            errs.append(float(aligned_distance(sim.positions(), goal, gs.grid)))
        gap = np.linalg.norm((flow_place - place)[on, :2], axis=-1)
        rows.append((str(name), *errs, float(1000 * gap.max())))
        print(
            json.dumps(
                {
                    "goal": str(name),
                    "scripted_mm": round(errs[0], 2),
                    "flow_place_mm": round(errs[1], 2),
                    "place_gap_mm": round(rows[-1][3], 1),
                }
            )
        )
    if not rows:
        raise SystemExit(f"error: no single-step goal in {args.goals} starts with {args.family!r}")
    s, f = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    out = {"goals": len(rows), "scripted_mm": round(float(s.mean()), 2)}
    out["flow_place_mm"] = round(float(f.mean()), 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
