"""How far off a policy's fit leaves the hard set's goals (issue 17, docs/camera.md, "The fit on
turned goals"): per goal, the policy is called once on the start state and the turned goal
(`ffan-camera`: both as the bundle's top camera sees them; `ffan`: the meshes), and its fit T
(goal ~ T obs) is compared with the true one, which the goal set records (the aligned goal
turned by `rotation_deg` about its centre and moved). One JSON line per method:

- `rotation_error_deg_*`: the fitted turn's error modulo 90 deg (a square cloth's quarter
  turns fold it alike, `best_turned_fit`);
- `misalignment_mm_*`: the goal's mesh state moved back by the fit, T^-1 goal, against the
  aligned goal's mesh state under the best of the cloth's four quarter turns about its centre:
  the symmetric Chamfer distance of the two vertex sets (0 for the true fit, whatever the
  camera saw);
- `shift_mm_*`: the distance between those two states' centroids (the fit's translation error,
  with its turn's);
- with `--criterion` (camera only), `criterion_mm` at the fit and at the true fit (its best
  quarter turn): the Chamfer distance of the predicted shape obs + flow to the aligned goal
  cloud, by `camera_flownet` (the turned fits' score), and how often the true fit scores lower.

Usage: python experiments/tools/camera_alignment_error.py CKPT [--methods ffan-camera,ffan]
       [--goals DIR] [--set hard] [--criterion] [--per-goal]
"""

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.align.shape import chamfer_distance
from ffan_jax.checkpoints import load_policy, load_trained
from ffan_jax.data.goals import load_goal_set
from ffan_jax.data.loader import single_graph
from ffan_jax.eval.closed_loop import CameraViews
from ffan_jax.geometry import rotation_z
from ffan_jax.models.graphs import batch_neighbour_graph
from ffan_jax.policy.alignment import iterative_flow
from ffan_jax.sim.cloth import ClothConfig
from ffan_jax.sim.folds import flat_cloth_edges
from ffan_jax.sim.observe import CloudConfig


def _quarter_turns(points: np.ndarray, centre: np.ndarray):
    for q in range(4):
        r = np.asarray(rotation_z(0.5 * np.pi * q), np.float64)
        yield q, (points - centre) @ r.T + centre


def misalignment(goal_mesh, aligned_mesh, rot, trans, centre):
    """(Chamfer mm, centroid shift mm, best quarter turn) of T^-1 goal against the aligned goal's
    mesh state turned by each quarter turn about `centre`."""
    back = (goal_mesh - trans) @ rot  # row-wise R^T (g - t)
    best = (np.inf, np.inf, 0)
    for q, ref in _quarter_turns(aligned_mesh, centre):
        d = np.linalg.norm(back[:, None] - ref[None], axis=-1)
        ch = 500.0 * (d.min(0).mean() + d.min(1).mean())
        if ch < best[0]:
            best = (ch, 1000.0 * float(np.linalg.norm((back.mean(0) - ref.mean(0))[:2])), q)
    return best


def _stats(name: str, x) -> dict:
    x = np.abs(np.asarray(x, np.float64))
    return {
        f"{name}_mean": round(float(x.mean()), 3),
        f"{name}_median": round(float(np.median(x)), 3),
    }


def measure(method: str, args, gs, goals, al, true_fits) -> None:
    """One method's JSON line (and, with `--per-goal`, one per goal)."""
    policy, params, info = load_policy(args.ckpt, method)
    camera = info.get("input") == "camera"
    if camera:
        views = CameraViews(ClothConfig(grid=gs.grid), CloudConfig(**info["cloud"]))
        o, om = views.clouds(gs.start.astype(np.float32))
        g, gm = views.clouds(gs.final_goals.astype(np.float32))
        call = jax.jit(policy)

        def act(i, call=call, o=o, om=om, g=g, gm=gm):
            return call(params, o[i], om[i], g[i], gm[i], jax.random.key(i))
    else:
        graph = single_graph(flat_cloth_edges(gs.grid), gs.start.shape[1])
        call = jax.jit(lambda p, a, b, k: policy(p, a, b, graph, k))
        start, final = gs.start.astype(np.float32), gs.final_goals.astype(np.float32)

        def act(i, call=call, start=start, final=final):
            return call(params, start[i], final[i], jax.random.key(i))

    crit = None
    if args.criterion and camera:
        net, _ = load_trained(os.path.join(args.ckpt, "camera_flownet"), "camera_flownet")
        k = info["policy"]["k"]

        @jax.jit
        def crit(o_, om_, g_, gm_, rot, trans):
            go = batch_neighbour_graph(o_[None], om_[None], k)
            gg = batch_neighbour_graph(g_[None], gm_[None], k)
            omf, gmf = om_[None].astype(jnp.float32), gm_[None].astype(jnp.float32)

            def fn(a, b):
                return net(go, a[None], b[None], omf, gg, gmf)[0]

            aligned_goal = (g_ - trans) @ rot
            f = iterative_flow(fn, o_, aligned_goal, 1)
            return chamfer_distance(o_ + f, aligned_goal, om_, gm_)

    rows = []
    for i, name in enumerate(gs.names):
        a = act(i)
        rot, trans = np.asarray(a.rotation, np.float64), np.asarray(a.translation, np.float64)
        est = np.degrees(np.arctan2(rot[1, 0], rot[0, 0]))
        d = (est - float(gs.rotation_deg[i]) + 180.0) % 360.0 - 180.0
        centre = gs.start[i].mean(0).astype(np.float64)
        ch, shift, q = misalignment(goals[i], al[i], rot, trans, centre)
        row = {"goal": str(name), "rotation_error_deg": round((d + 45.0) % 90.0 - 45.0, 2)}
        row.update(misalignment_mm=round(ch, 2), shift_mm=round(shift, 2))
        if crit is not None:
            rt, tt = true_fits[i]
            # The true fit composed with the quarter turn the estimate took (about the
            # observation's centre): the same fold of the cloth as the estimate's.
            qr = np.asarray(rotation_z(-0.5 * np.pi * q), np.float64)
            r2, t2 = rt @ qr, tt + rt @ (centre - qr @ centre)
            f32 = jnp.float32
            at_fit = crit(o[i], om[i], g[i], gm[i], f32(rot), f32(trans))
            at_true = crit(o[i], om[i], g[i], gm[i], f32(r2), f32(t2))
            row.update(criterion_fit_mm=round(1000 * float(at_fit), 2))
            row.update(criterion_true_mm=round(1000 * float(at_true), 2))
        rows.append(row)
        if args.per_goal:
            print(json.dumps({"method": method, **row}), flush=True)
    out = {"method": method, "ckpt": args.ckpt, "set": args.set, "goals": len(rows)}
    out.update(_stats("rotation_error_deg", [r["rotation_error_deg"] for r in rows]))
    out["rotation_error_over_2deg"] = int(sum(abs(r["rotation_error_deg"]) > 2.0 for r in rows))
    out.update(_stats("misalignment_mm", [r["misalignment_mm"] for r in rows]))
    out.update(_stats("shift_mm", [r["shift_mm"] for r in rows]))
    if crit is not None:
        out.update(_stats("criterion_fit_mm", [r["criterion_fit_mm"] for r in rows]))
        out.update(_stats("criterion_true_mm", [r["criterion_true_mm"] for r in rows]))
        out["true_fit_scores_lower"] = int(
            sum(r["criterion_true_mm"] < r["criterion_fit_mm"] for r in rows)
        )
    print(json.dumps(out), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--methods", default="ffan-camera,ffan")
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--set", default="hard")
    ap.add_argument("--criterion", action="store_true")
    ap.add_argument("--per-goal", action="store_true")
    args = ap.parse_args()
    gs = load_goal_set(os.path.join(args.goals, f"{args.set}.npz"))
    aligned = load_goal_set(os.path.join(args.goals, "aligned.npz"))
    if list(gs.names) != list(aligned.names):
        raise SystemExit(f"error: {args.set} and aligned hold different goals")
    goals, al = gs.final_goals.astype(np.float64), aligned.final_goals.astype(np.float64)
    true_fits = []
    for i in range(len(gs.names)):
        r = np.asarray(rotation_z(np.deg2rad(float(gs.rotation_deg[i]))), np.float64)
        true_fits.append((r, goals[i].mean(0) - r @ al[i].mean(0)))
    for method in args.methods.split(","):
        measure(method, args, gs, goals, al, true_fits)


if __name__ == "__main__":
    main()
