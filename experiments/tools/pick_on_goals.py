"""Where a bundle's policy picks on a goal set's first actions, per fold family, against the
script that made each goal: how often pick 1 lies within 2 cm of a scripted pick, how often it
is a cloth corner (within 2 grid cells of one), and how often it uses as many arms as the
script. The policy runs without alignment (`ffan-noalign`) on the (start, final goal) pairs,
so only its flow and PickNet matter.

Usage: python experiments/tools/pick_on_goals.py CKPT [--goals DIR]
(DIR holds aligned.npz: the committed set by default, or one from `other_fold_goals.py`.)
"""

import argparse
import json
import os

import jax
import numpy as np
from goal_flow_error import family  # a sibling tool: this script's directory is on sys.path

from ffan_jax.checkpoints import load_policy
from ffan_jax.data.goals import load_goal_set
from ffan_jax.data.loader import single_graph
from ffan_jax.sim.folds import flat_cloth_edges

WITHIN = 0.02  # m
CORNER_CELLS = 2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--goals", default="datasets/goals")
    args = ap.parse_args()
    gs = load_goal_set(os.path.join(args.goals, "aligned.npz"))
    policy, params, _ = load_policy(args.ckpt, "ffan-noalign")
    graph = single_graph(flat_cloth_edges(gs.grid), gs.start.shape[1])
    act = jax.jit(lambda o, g, k: policy(params, o, g, graph, k))
    r = gs.grid - 1
    rows = {}
    for i, name in enumerate(gs.names):
        a = act(
            gs.start[i].astype(np.float32),
            gs.final_goals[i].astype(np.float32),
            jax.random.PRNGKey(i),
        )
        v1 = int(a.pick_vertex[0])
        true = gs.pick_vertex[i, 0][gs.pick_vertex[i, 0] >= 0]
        near = np.linalg.norm(gs.start[i][true] - gs.start[i][v1], axis=-1).min() < WITHIN
        ij = np.array(divmod(v1, gs.grid))
        corner = bool(np.all(np.minimum(ij, r - ij) <= CORNER_CELLS))
        same_arms = int(np.asarray(a.arms).sum()) == len(true)
        rows.setdefault(family(name), []).append((near, corner, same_arms))
    total = [x for v in rows.values() for x in v]
    for f, v in [*rows.items(), ("all", total)]:
        v = np.asarray(v, float)
        print(
            json.dumps(
                {
                    "family": f,
                    "goals": len(v),
                    "pick1_within2cm_of_scripted_pct": round(100 * v[:, 0].mean(), 1),
                    "pick1_at_corner_pct": round(100 * v[:, 1].mean(), 1),
                    "arms_as_scripted_pct": round(100 * v[:, 2].mean(), 1),
                }
            )
        )


if __name__ == "__main__":
    try:
        main()
    except (FileNotFoundError, ValueError) as e:  # a missing bundle or goal set: one line
        raise SystemExit(f"error: {e}") from None
