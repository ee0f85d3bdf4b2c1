"""The hard set's alignment error per goal: the same `estimate_alignment` and RANSAC keys as
`ffan flow-eval --search --shape-rounds R --search-place P`, with the goals whose recovered
angle is more than 2 deg off (modulo 90 deg) named.

Usage: python experiments/tools/hard_alignment_per_goal.py CKPT_OR_RUN [--place edges] [--rounds 2]
    [--score inliers|shape|chamfer] [--static M] [--angles 24] [--guard]
    [--flow-average none|half-turn|mesh]
(CKPT_OR_RUN holds flownet/ and, when trained, align_flownet/, which then runs the first pass.)
"""

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.checkpoints import load_trained
from ffan_jax.data.goals import load_goal_set
from ffan_jax.data.loader import single_graph
from ffan_jax.policy import (
    FLOW_AVERAGES,
    SEARCH_PLACES,
    SEARCH_SCORES,
    PolicyConfig,
    estimate_alignment,
)
from ffan_jax.sim.folds import flat_cloth_edges
from ffan_jax.train.goal_eval import RANSAC, angle_error_deg, load_goal_pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--place", choices=SEARCH_PLACES, default="edges")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--score", choices=SEARCH_SCORES, default="inliers", help="search_score")
    ap.add_argument("--static", type=float, default=0.0, help="PolicyConfig.shape_static (m)")
    ap.add_argument("--guard", action="store_true", help="PolicyConfig.shape_guard")
    ap.add_argument("--angles", type=int, default=24, help="PolicyConfig.search_angles")
    ap.add_argument(
        "--flow-average", choices=tuple(FLOW_AVERAGES), default="none", help="the shape rounds'"
    )
    args = ap.parse_args()
    model, _ = load_trained(os.path.join(args.ckpt, "flownet"), "flownet")
    align_dir = os.path.join(args.ckpt, "align_flownet")
    first = load_trained(align_dir, "align_flownet")[0] if os.path.isdir(align_dir) else None
    pairs = load_goal_pairs(args.goals)
    names = load_goal_set(os.path.join(args.goals, "hard.npz")).names
    g1 = single_graph(flat_cloth_edges(pairs.grid), pairs.hard_obs.shape[1])
    cfg = PolicyConfig(
        iterations=1,
        ransac=RANSAC,
        first_pass="search",
        shape_rounds=args.rounds,
        search_place=args.place,
        shape_static=args.static,
        search_score=args.score,
        search_angles=args.angles,
        shape_guard=args.guard,
        flow_average=args.flow_average,
    )
    first_fn = None if first is None else (lambda o, g: first(g1, o[None], g[None])[0])

    @jax.jit
    def one(o, g, k):
        flow_fn = lambda a, b: model(g1, a[None], b[None])[0]  # noqa: E731
        return estimate_alignment(flow_fn, o, g, k, cfg, first_fn).rotation

    rots = [
        np.asarray(one(jnp.asarray(o), jnp.asarray(g), jax.random.PRNGKey(i)))
        for i, (o, g) in enumerate(zip(pairs.hard_obs, pairs.hard_goal, strict=True))
    ]
    err = np.abs(angle_error_deg(np.stack(rots), pairs.hard_deg))
    out = {
        "align_flownet": first is not None,
        "search_score": args.score,
        "shape_guard": args.guard,
        "flow_average": args.flow_average,
        "within2_pct": float(100.0 * np.mean(err <= 2.0)),
        "median_deg": float(np.median(err)),
        "off_by_more_than_2_deg": {
            n: round(float(e), 1) for n, e in zip(names, err, strict=True) if e > 2.0
        },
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
