"""The camera policy's fit on one goal, under setting variants (issue 17, docs/camera.md, "Local
refinement"): which of the alignment's parts turns a goal. The goal's start and final goal
state are seen by the bundle's camera, the policy (`ffan-camera`, the bundle's
camera_policy.json under each variant's overrides) is called once, and its estimated rotation
(deg) and translation (mm) are printed, one JSON line per variant: the bundle's settings, no
shape rounds, no turned fits, no identity check, and neither shape rounds nor turned fits.

Usage: python experiments/tools/camera_goal_rotation.py CKPT GOAL [--set aligned] [--goals DIR]
"""

import argparse
import json
import os

import jax
import numpy as np

from ffan_jax.checkpoints import load_policy
from ffan_jax.data.goals import load_goal_set
from ffan_jax.eval.closed_loop import CameraViews
from ffan_jax.sim.cloth import ClothConfig
from ffan_jax.sim.observe import CloudConfig

VARIANTS = (
    {},
    {"shape_rounds": 0},
    {"fit_turns": 1},
    {"keep_identity": False},
    {"shape_rounds": 0, "fit_turns": 1},
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("goal", help="the goal's name in the set")
    ap.add_argument("--set", default="aligned")
    ap.add_argument("--goals", default="datasets/goals")
    args = ap.parse_args()
    gs = load_goal_set(os.path.join(args.goals, f"{args.set}.npz"))
    names = [str(n) for n in gs.names]
    if args.goal not in names:
        raise SystemExit(f"error: no goal {args.goal!r} in {args.set}; it has {names}")
    i = names.index(args.goal)
    for over in VARIANTS:
        policy, params, info = load_policy(args.ckpt, "ffan-camera", **over)
        views = CameraViews(ClothConfig(grid=gs.grid), CloudConfig(**info["cloud"]))
        o, om = views.clouds(gs.start[i : i + 1].astype(np.float32))
        g, gm = views.clouds(gs.final_goals[i : i + 1].astype(np.float32))
        act = jax.jit(policy)(params, o[0], om[0], g[0], gm[0], jax.random.key(0))
        r = np.asarray(act.rotation)
        row = {
            "goal": args.goal,
            "overrides": over,
            "rotation_deg": float(np.degrees(np.arctan2(r[1, 0], r[0, 0]))),
            "translation_mm": [float(x) for x in 1000.0 * np.asarray(act.translation)],
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
