"""A bundle's FlowNet on a goal set's (start, final goal) pairs, per fold family: the flow
error (mm, index-matched ground truth, flow = goal - start) next to zero flow's, and the same
error at the goals' scripted pick vertices alone (`pick_flow_error_mm`: the place error of a
policy that picks them, `goal_eval.aligned_pick_flow_error_mm`), on the committed aligned set or
on any other (`other_fold_goals.py` writes one).

The flow is the policy's second pass at K = 1: one FlowNet pass (as in
`goal_eval.aligned_flow_error_mm`, the training's validation) averaged over the maps of
`--flow-average` (`PolicyConfig.flow_average`; default: the bundle's policy.json, else none).
The summary line also gives the single pass's error. `--each-map`: first one line per symmetry
of the square (the scene mapped about the start's centroid, the flow mapped back, no average),
the reason `flow_average="mesh"` takes the four it takes. `--per-goal`: one line per goal with
its error and the single pass's; the summary counts the goals the average lowers.

Usage: python experiments/tools/goal_flow_error.py CKPT [--goals DIR] [--stage flownet]
       [--flow-average {bundle,none,half-turn,mesh}] [--each-map] [--per-goal]
"""

import argparse
import json
import os
import re

import jax
import numpy as np

from ffan_jax.checkpoints import bundled_policy, load_trained
from ffan_jax.data.goals import load_goal_set
from ffan_jax.data.loader import single_graph
from ffan_jax.policy import FLOW_AVERAGES, flow_averaged
from ffan_jax.sim.folds import flat_cloth_edges
from ffan_jax.train.goal_eval import pick_epe_mm

# The eight symmetries of the square, as in-plane maps x -> M x about the start's centroid.
SQUARE_MAPS = {
    "identity": ((1.0, 0.0), (0.0, 1.0)),
    "quarter turn": ((0.0, -1.0), (1.0, 0.0)),
    "half turn": ((-1.0, 0.0), (0.0, -1.0)),
    "three-quarter turn": ((0.0, 1.0), (-1.0, 0.0)),
    "reflection x -> -x": ((-1.0, 0.0), (0.0, 1.0)),
    "reflection y -> -y": ((1.0, 0.0), (0.0, -1.0)),
    "reflection across x = y": ((0.0, 1.0), (1.0, 0.0)),
    "reflection across x = -y": ((0.0, -1.0), (-1.0, 0.0)),
}


def family(name: str) -> str:
    """A goal's family: its name without a trailing index or corner/side tag."""
    return re.sub(r"(-\d+|-[xy][+-]([xy][+-])?)$", "", name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--stage", default="flownet", choices=("flownet", "align_flownet"))
    ap.add_argument("--flow-average", default="bundle", choices=("bundle", *FLOW_AVERAGES))
    ap.add_argument("--each-map", action="store_true")
    ap.add_argument("--per-goal", action="store_true")
    args = ap.parse_args()
    stage_dir = os.path.join(args.ckpt, args.stage)
    if not os.path.isdir(stage_dir):
        raise SystemExit(f"error: {stage_dir} not found (a bundle holds flownet/)")
    average = args.flow_average
    if average == "bundle":  # the bundle's policy.json, checked; "none" without one
        average = bundled_policy(args.ckpt).get("flow_average", "none")
    model, _ = load_trained(stage_dir, args.stage)
    gs = load_goal_set(os.path.join(args.goals, "aligned.npz"))
    obs = np.asarray(gs.start, np.float32)
    goal = np.asarray(gs.final_goals, np.float32)
    graph = single_graph(flat_cloth_edges(gs.grid), obs.shape[1])

    def flows(maps):
        @jax.jit
        def one(o, g):
            return flow_averaged(lambda a, b: model(graph, a[None], b[None])[0], o, g, maps)

        return np.stack([np.asarray(one(o, g)) for o, g in zip(obs, goal, strict=True)])

    def epe(pred):
        return 1000 * np.linalg.norm(pred - (goal - obs), axis=-1).mean(-1)

    if args.each_map:
        for name, m in SQUARE_MAPS.items():
            row = {"map": name, "in_flow_average_mesh": m in FLOW_AVERAGES["mesh"]}
            print(json.dumps({**row, "flow_error_mm": round(float(epe(flows([m])).mean()), 2)}))
    single = epe(flows(FLOW_AVERAGES["none"]))
    pred = flows(FLOW_AVERAGES[average])
    err = epe(pred)
    if args.per_goal:
        for name, e, e1 in zip(gs.names, err, single, strict=True):
            row = {"goal": str(name), "flow_error_mm": round(float(e), 2)}
            print(json.dumps({**row, "single_pass_flow_error_mm": round(float(e1), 2)}))
    zero = 1000 * np.linalg.norm(goal - obs, axis=-1).mean(-1)
    picks = np.asarray(gs.pick_vertex[:, 0])
    at_pick = pick_epe_mm(pred, goal - obs, picks)
    zero_at_pick = pick_epe_mm(0.0 * pred, goal - obs, picks)
    fams = np.array([family(n) for n in gs.names])
    for f in dict.fromkeys(fams):
        m = fams == f
        row = {"family": f, "goals": int(m.sum()), "flow_error_mm": round(float(err[m].mean()), 2)}
        row["zero_flow_mm"] = round(float(zero[m].mean()), 2)
        row["pick_flow_error_mm"] = round(float(at_pick[m].mean()), 2)
        print(json.dumps({**row, "pick_zero_flow_mm": round(float(zero_at_pick[m].mean()), 2)}))
    print(
        json.dumps(
            {
                "goals_dir": args.goals,
                "stage": args.stage,
                "goals": len(err),
                "flow_average": average,
                "flow_error_mm": round(float(err.mean()), 2),
                "single_pass_flow_error_mm": round(float(single.mean()), 2),
                "goals_below_single_pass": int((err < single).sum()),
                "zero_flow_mm": round(float(zero.mean()), 2),
                "pick_flow_error_mm": round(float(at_pick.mean()), 2),
                "pick_zero_flow_mm": round(float(zero_at_pick.mean()), 2),
            }
        )
    )


if __name__ == "__main__":
    try:
        main()
    except (FileNotFoundError, ValueError) as e:  # a missing bundle or goal set: one line
        raise SystemExit(f"error: {e}") from None
