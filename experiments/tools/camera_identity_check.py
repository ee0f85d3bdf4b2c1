"""What the camera policy's identity check compares (issue 17, docs/camera.md, "Shape rounds
and turned fits"): on a goal set's (start, goal) pairs seen by the bundle's camera, the
Chamfer distance of the predicted shape obs + flow (the bundle's `camera_flownet`, one pass,
no maps) to the goal as given, to the goal aligned by the policy's first pass (its search
with the identity check off), and to the goal aligned by the truth (the aligned set's goal
seen by the camera: the hard and other turned sets are the aligned set's goals turned), each
without and with the policy's tolerance of half the goal cloud's spacing.

Usage: python experiments/tools/camera_identity_check.py CKPT [--set hard] [--shape-rounds N]
       [--fit-turns N] [--limit N] [--per-goal]

Prints one JSON line: the three mean distances (mm) each way, how often the goal as given
explains the predicted shape at least as well as the policy's fit (which the identity check
would keep) and as the true fit, and (`truth_turned_mm`) the distance, without tolerance, to
the truly aligned goal turned by 0, 90, 180 and 270 deg about the observation's centroid: as
good goals for a flat square cloth, which an equivariant FlowNet would explain equally well;
and how far the fit's angle is from the truth's, to the nearest quarter turn.
"""

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.align.shape import chamfer_distance, cloud_spacing
from ffan_jax.checkpoints import load_policy, load_trained
from ffan_jax.data.goals import load_goal_set
from ffan_jax.eval.closed_loop import CameraViews
from ffan_jax.geometry import rotation_z
from ffan_jax.models.graphs import batch_neighbour_graph
from ffan_jax.sim.cloth import ClothConfig
from ffan_jax.sim.observe import CloudConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--set", default="hard")
    ap.add_argument("--shape-rounds", type=int, default=None)
    ap.add_argument("--fit-turns", type=int, default=None)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--per-goal", action="store_true")
    args = ap.parse_args()
    over = {"keep_identity": False}
    if args.shape_rounds is not None:
        over["shape_rounds"] = args.shape_rounds
    if args.fit_turns is not None:
        over["fit_turns"] = args.fit_turns
    policy, params, info = load_policy(args.ckpt, "ffan-camera", **over)
    stage = info["flow_stage"]
    model, cfg = load_trained(os.path.join(args.ckpt, stage), stage)
    k = int(info["policy"]["k"])
    aligned = load_goal_set(os.path.join(args.goals, "aligned.npz"))
    gs = load_goal_set(os.path.join(args.goals, f"{args.set}.npz"))
    if list(gs.names) != list(aligned.names):
        raise SystemExit(f"error: {args.set}'s goals are not the aligned set's, turned")
    n = len(gs.names) if args.limit is None else min(args.limit, len(gs.names))
    views = CameraViews(ClothConfig(grid=gs.grid), CloudConfig(**info["cloud"]))
    obs, om = views.clouds(gs.start[:n].astype(np.float32))
    goal, gm = views.clouds(gs.final_goals[:n].astype(np.float32))
    truth, tm = views.clouds(aligned.final_goals[:n].astype(np.float32))

    @jax.jit
    def distances(o, m, g, gmask):
        go = batch_neighbour_graph(o[None], m[None], k)
        gg = batch_neighbour_graph(g[None], gmask[None], k)
        mf, gf = m[None].astype(jnp.float32), gmask[None].astype(jnp.float32)
        shape = o + model(go, o[None], g[None], mf, gg, gf)[0]
        tol = 0.5 * cloud_spacing(g, gmask)
        return jnp.stack([chamfer_distance(shape, g, m, gmask, t) for t in (0.0, tol)])

    act = jax.jit(policy)
    rows, turned, off = [], np.zeros((n, 4)), np.zeros(n)
    for i in range(n):
        a = act(params, obs[i], om[i], goal[i], gm[i], jax.random.key(i))
        r, t = np.asarray(a.rotation), np.asarray(a.translation)
        fit = ((goal[i] - t) @ r).astype(np.float32)
        d = [
            np.asarray(distances(obs[i], om[i], g, m))
            for g, m in ((goal[i], gm[i]), (fit, gm[i]), (truth[i], tm[i]))
        ]
        rows.append(1000.0 * np.stack(d))  # (3 goals, 2 tolerances)
        # The fit's angle from the truth's, to the nearest quarter turn (deg).
        deg = float(np.degrees(np.arctan2(r[1, 0], r[0, 0])))
        off[i] = abs((deg - float(gs.rotation_deg[i]) + 45.0) % 90.0 - 45.0)
        c = np.zeros(3, np.float32)
        c[:2] = obs[i][om[i], :2].mean(0)
        for q in range(4):
            rq = np.asarray(rotation_z(0.5 * np.pi * q), np.float32)
            turned_goal = ((truth[i] - c) @ rq.T + c).astype(np.float32)
            turned[i, q] = 1000.0 * float(distances(obs[i], om[i], turned_goal, tm[i])[0])
        if args.per_goal:
            print(
                json.dumps(
                    {
                        "goal": str(gs.names[i]),
                        "fit_deg": round(deg, 1),
                        "given_fit_truth_mm": np.round(rows[-1].astype(float), 3).tolist(),
                    }
                )
            )
    x = np.stack(rows)  # (n, 3, 2)
    out = {"set": args.set, "goals": n, **{k: v for k, v in over.items() if k != "keep_identity"}}
    for j, name in enumerate(("no_tolerance", "tolerance")):
        out[name] = {
            "given_mm": round(float(x[:, 0, j].mean()), 3),
            "fit_mm": round(float(x[:, 1, j].mean()), 3),
            "truth_mm": round(float(x[:, 2, j].mean()), 3),
            "given_kept_over_fit": int((x[:, 0, j] <= x[:, 1, j]).sum()),
            "given_kept_over_truth": int((x[:, 0, j] <= x[:, 2, j]).sum()),
        }
    out["truth_turned_mm"] = np.round(turned.mean(0), 3).tolist()
    out["fit_within_5_deg_of_a_quarter_turn_of_truth"] = int((off < 5.0).sum())
    out["fit_off_a_quarter_turn_median_deg"] = round(float(np.median(off)), 2)
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
