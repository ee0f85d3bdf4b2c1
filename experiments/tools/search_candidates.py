"""The rotation search's candidates on named hard goals: for each candidate angle, its best
placement by RANSAC inliers and by the shape-chamfer score (the Chamfer distance of the
predicted shape obs + flow to the candidate), each with its fit's error modulo 90 deg; then
which candidate each ranking picks. It shows why one ranking misses a goal the other finds
(docs/alignment.md, "Ranking by the predicted shape's Chamfer distance"). The first pass's
FlowNet, keys and search settings are `hard_alignment_per_goal.py`'s.

Usage: python experiments/tools/search_candidates.py CKPT GOAL [GOAL ...] [--goals DIR]
    [--place edges]
"""

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.align.shape import chamfer_distance
from ffan_jax.checkpoints import load_trained
from ffan_jax.data.goals import load_goal_set
from ffan_jax.data.loader import single_graph
from ffan_jax.policy import SEARCH_PLACES, PolicyConfig, search_candidates
from ffan_jax.sim.folds import flat_cloth_edges
from ffan_jax.train.goal_eval import RANSAC, angle_error_deg, load_goal_pairs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("goal", nargs="+", help="hard-set goal names, e.g. half-fold-y-")
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--place", choices=SEARCH_PLACES, default="edges")
    args = ap.parse_args(argv)
    if not os.path.isdir(os.path.join(args.ckpt, "flownet")):
        print(f"error: {args.ckpt} has no flownet/", file=sys.stderr)
        return 1
    names = [str(n) for n in load_goal_set(os.path.join(args.goals, "hard.npz")).names]
    unknown = [g for g in args.goal if g not in names]
    if unknown:
        print(f"error: no hard goal named {unknown}; the set has {names}", file=sys.stderr)
        return 1
    model, _ = load_trained(os.path.join(args.ckpt, "flownet"), "flownet")
    align_dir = os.path.join(args.ckpt, "align_flownet")
    first = load_trained(align_dir, "align_flownet")[0] if os.path.isdir(align_dir) else model
    pairs = load_goal_pairs(args.goals)
    g1 = single_graph(flat_cloth_edges(pairs.grid), pairs.hard_obs.shape[1])
    cfg = PolicyConfig(iterations=1, ransac=RANSAC, first_pass="search", search_place=args.place)

    @jax.jit
    def run(o, g, k):
        found = search_candidates(lambda a, b: first(g1, a[None], b[None])[0], o, g, k, cfg)
        cham = jax.vmap(lambda f, c: chamfer_distance(o + f, c))(found.flows, found.cands)
        return found.angles, found.fits.score, found.fits.rotation, cham

    for name in args.goal:
        i = names.index(name)
        o, g = jnp.asarray(pairs.hard_obs[i]), jnp.asarray(pairs.hard_goal[i])
        # The keys of hard_alignment_per_goal.py (goal i: PRNGKey(i)).
        angles, inl, rot, cham = (np.asarray(x) for x in run(o, g, jax.random.PRNGKey(i)))
        err = angle_error_deg(rot, np.full(len(rot), pairs.hard_deg[i]))
        n_p = len(rot) // cfg.search_angles
        for a in range(cfg.search_angles):
            js = np.arange(n_p) + n_p * a
            ji, jc = js[np.argmax(inl[js])], js[np.argmin(cham[js])]
            row = {
                "goal": name,
                "candidate_deg": round(float(np.degrees(angles[ji])), 1),
                "most_inliers": int(inl[ji]),
                "its_fit_err_deg": round(float(err[ji]), 1),
                "lowest_chamfer_mm": round(1000 * float(cham[jc]), 2),
                "its_fit_err_deg_chamfer": round(float(err[jc]), 1),
            }
            print(json.dumps(row))
        bi, bc = int(np.argmax(inl)), int(np.argmin(cham))
        pick = {
            "goal": name,
            "true_deg": round(float(pairs.hard_deg[i]), 1),
            "inliers_pick": {
                "deg": round(float(np.degrees(angles[bi])), 1),
                "inliers": int(inl[bi]),
                "chamfer_mm": round(1000 * float(cham[bi]), 2),
                "fit_err_deg": round(float(err[bi]), 1),
            },
            "shape_chamfer_pick": {
                "deg": round(float(np.degrees(angles[bc])), 1),
                "inliers": int(inl[bc]),
                "chamfer_mm": round(1000 * float(cham[bc]), 2),
                "fit_err_deg": round(float(err[bc]), 1),
            },
        }
        print(json.dumps(pick))
    return 0


if __name__ == "__main__":
    sys.exit(main())
