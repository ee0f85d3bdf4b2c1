"""A bundle's FlowNet on a goal set's (start, final goal) pairs seen by the top camera (issue 17,
docs/camera.md): each start and each goal state rendered and turned into a cloud of at most
1,000 points (`ffan_jax.sim.observe`, the closed loop's `CameraViews`, with the camera each
stage was trained for: 64 px, or 128 px for a FlowNet of 4.2 mm pixels), each observed point
labelled with its material's flow (`ffan_jax.data.camera.surface_flow`), and the flow error
(mm, mean over the observed points) of one FlowNet pass (K = 1, the policy's second pass on an
aligned goal) next to zero flow's. `pick_flow_error_mm` is the error at the observed point
nearest each of the goal's first expert pick vertices (where the policy's place comes from:
place = pick + flow), `pick_offset_mm` that point's distance from its vertex, and
`pick_flow_length_ratio_median` the predicted flow's length there over the exact flow's (in
the plane; under 1: the FlowNet under-folds); `--per-pick` also prints it for each pick, with
its goal's name and the exact flow's length.

Usage: python experiments/tools/camera_goal_flow_error.py CKPT [--goals DIR] [--set aligned]
       [--stages camera_flownet,camera_final_flownet,flownet] [--image-size PX]
       [--pick-reach R] [--place-fit K] [--per-pick]

Each stage is the bundle's directory of that name (`camera_flownet`: trained on camera clouds;
`camera_final_flownet`: the second pass's, with a local refinement; `flownet`: the mesh
FlowNet, given the clouds on 8-neighbour graphs); one JSON line each (a missing one says so).
`along_flow_error_by_radius_mm` is the mean error along the exact flow's direction (under 0:
short of it) over the observed points whose exact flow exceeds 5 cm, binned by each point's
distance from its cloud's centroid over the cloud's largest (the bins' upper edges are the
keys; the cloth's corners lie beyond 0.95). `--image-size` renders both clouds with a camera
of that many pixels instead of the one each stage was trained for (still cut to 1,000 points
by farthest-point sampling).

`grasp_error_mm` is what a pick at that observed point does to the cloth: the gripper takes the
vertex nearest it at its offset (`ClothConfig.grasp_at="point"`), so that vertex lands off its
goal position by the flow's error there; `grasped_pick_vertex_pct` is how often that vertex is
the expert's. With `--pick-reach R` the same for the pick moved out by `policy.camera.reach_out`
(`reach_*`, the flow extrapolated by the predicted flow's gradient) and, as a bound, by the
exact flow's (`reach_exact_gradient_grasp_error_mm`). With `--place-fit K` also with the
place in the plane where the rigid motion fitted to the predicted flow of the K observed points
nearest the pick takes it (`policy.camera.rigid_place`, the camera policy's `place_fit`):
`fit_grasp_error_mm` and, with `--pick-reach`, `reach_fit_grasp_error_mm`.
"""

import argparse
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.checkpoints import load_trained
from ffan_jax.data.camera import surface_flow
from ffan_jax.data.goals import load_goal_set
from ffan_jax.eval.closed_loop import CameraViews
from ffan_jax.models.graphs import batch_neighbour_graph
from ffan_jax.policy.camera import reach_out, rigid_place
from ffan_jax.sim.cloth import ClothConfig
from ffan_jax.sim.observe import cloud_for_pixel


def _flow(model, k: int, o, m, g, n):
    """One FlowNet pass from the padded cloud o (mask m) to the padded goal g (mask n)."""
    go = batch_neighbour_graph(o[None], m[None], k)
    gg = batch_neighbour_graph(g[None], n[None], k)
    mf, nf = m[None].astype(jnp.float32), n[None].astype(jnp.float32)
    return model(go, o[None], g[None], mf, gg, nf)[0]


_RADIUS_BINS = (0.5, 0.8, 0.95, 1.0)


def _along_by_radius(obs, om, flow, pred) -> dict:
    """{bin's upper edge: mean error (mm) along the exact flow} over the points of exact flow
    over 5 cm, by distance from the cloud's centroid over its largest (see the docstring)."""
    rad, err = [], []
    for o, m, f, p in zip(obs, om, flow, pred, strict=True):
        xy, t, q = o[m, :2], f[m, :2], p[m, :2]
        r = np.linalg.norm(xy - xy.mean(0), axis=1)
        length = np.linalg.norm(t, axis=1)
        far = length > 0.05
        rad.append((r / r.max())[far])
        err.append((np.sum(q * t, 1) / np.maximum(length, 1e-9) - length)[far])
    rad, err = np.concatenate(rad), np.concatenate(err)
    out, lo = {}, 0.0
    for hi in _RADIUS_BINS:
        sel = (rad >= lo) & ((rad < hi) if hi < 1.0 else (rad <= hi))
        out[f"{hi:g}"] = 1000.0 * float(err[sel].mean()) if sel.any() else None
        lo = hi
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--set", default="aligned")
    ap.add_argument("--stages", default="camera_flownet,camera_final_flownet,flownet")
    ap.add_argument("--image-size", type=int, default=None, help="px, both clouds' camera")
    ap.add_argument("--pick-reach", type=float, default=None, help="the picks moved out so")
    ap.add_argument("--place-fit", type=int, default=None, help="places by a rigid fit of K points")
    ap.add_argument("--per-pick", action="store_true", help="a JSON line per expert pick too")
    args = ap.parse_args()
    gs = load_goal_set(os.path.join(args.goals, f"{args.set}.npz"))
    for stage in args.stages.split(","):
        stage_dir = os.path.join(args.ckpt, stage)
        if not os.path.isdir(stage_dir):
            print(json.dumps({"stage": stage, "missing": stage_dir}))
            continue
        model, cfg = load_trained(stage_dir, stage)
        # The camera the stage was trained for (the mesh FlowNet: the 64 px one).
        cloud = cloud_for_pixel(float(cfg[stage].get("camera", {}).get("pixel", 0.0084)))
        if args.image_size is not None:
            cloud = dataclasses.replace(cloud, image_size=args.image_size)
        views = CameraViews(ClothConfig(grid=gs.grid), cloud)
        obs, om = views.clouds(gs.start.astype(np.float32))
        goal, gm = views.clouds(gs.final_goals.astype(np.float32))
        flow = np.zeros_like(obs)
        for i in range(len(obs)):
            flow[i, om[i]] = surface_flow(obs[i, om[i]], gs.start[i], gs.final_goals[i], gs.grid)[0]
        zero = 1000.0 * float(np.linalg.norm(flow, axis=-1)[om].mean())
        k = int(cfg[stage].get("camera", {}).get("k", 8))

        one = jax.jit(lambda o, m, g, n, model=model, k=k: _flow(model, k, o, m, g, n))
        pred = np.stack([np.asarray(one(*a)) for a in zip(obs, om, goal, gm, strict=True)])
        e = np.linalg.norm(pred - flow, axis=-1)
        pick_e, pick_d, ratio = [], [], []
        grasp = {"": [], "reach_": [], "reach_exact_gradient_": [], "fit_": [], "reach_fit_": []}
        hit = {"": [], "reach_": []}
        for i in range(len(obs)):
            true_flow = gs.final_goals[i] - gs.start[i]  # each vertex's

            def grasped(point, point_flow, i=i, true_flow=true_flow):
                u = int(np.argmin(np.linalg.norm(gs.start[i] - point, axis=-1)))
                return u, float(np.linalg.norm(point_flow - true_flow[u]))

            for v in gs.pick_vertex[i, 0]:
                if v < 0:
                    continue
                d = np.linalg.norm(obs[i] - gs.start[i, v], axis=-1)
                d[~om[i]] = np.inf
                j = int(np.argmin(d))
                pick_e.append(e[i, j])
                pick_d.append(d[j])
                ratio.append(np.linalg.norm(pred[i, j, :2]) / np.linalg.norm(flow[i, j, :2]))
                if args.per_pick:
                    pick_row = {
                        "stage": stage,
                        "goal": str(gs.names[i]),
                        "vertex": int(v),
                        "exact_flow_mm": 1000.0 * float(np.linalg.norm(flow[i, j, :2])),
                        "flow_error_mm": 1000.0 * float(e[i, j]),
                        "flow_length_ratio": float(ratio[-1]),
                    }
                    print(json.dumps(pick_row))
                u, err = grasped(obs[i, j], pred[i, j])
                grasp[""].append(err)
                hit[""].append(u == v)

                def fitted(point, point_flow, cloud=(obs[i], om[i], pred[i])):
                    # the place in the plane by the rigid fit; the height from the point's flow
                    to = rigid_place(*map(jnp.asarray, (point, *cloud)), args.place_fit)
                    return np.concatenate([np.asarray(to)[:2] - point[:2], point_flow[2:]])

                if args.place_fit:
                    grasp["fit_"].append(grasped(obs[i, j], fitted(obs[i, j], pred[i, j]))[1])
                if args.pick_reach is not None:
                    for name, f in (("reach_", pred[i]), ("reach_exact_gradient_", flow[i])):
                        p2, f2 = reach_out(
                            *map(jnp.asarray, (obs[i, j], obs[i], om[i], f)), args.pick_reach
                        )
                        f2 = np.asarray(f2) + (pred[i, j] - f[j])  # the predicted flow there
                        u2, err2 = grasped(np.asarray(p2), f2)
                        grasp[name].append(err2)
                        if name == "reach_":
                            hit[name].append(u2 == v)
                            if args.place_fit:
                                f3 = fitted(np.asarray(p2), f2)
                                grasp["reach_fit_"].append(grasped(np.asarray(p2), f3)[1])
        along = _along_by_radius(obs, om, flow, pred)
        row = {
            "stage": stage,
            "set": args.set,
            "goals": len(obs),
            "flow_error_mm": 1000.0 * float(e[om].mean()),
            "zero_flow_mm": zero,
            "pick_flow_error_mm": 1000.0 * float(np.mean(pick_e)),
            "pick_offset_mm": 1000.0 * float(np.mean(pick_d)),
            "pick_flow_length_ratio_median": float(np.median(ratio)),
            **{f"{n}grasp_error_mm": 1000.0 * float(np.mean(x)) for n, x in grasp.items() if x},
            **{
                f"{n}grasped_pick_vertex_pct": 100.0 * float(np.mean(x))
                for n, x in hit.items()
                if x
            },
            "along_flow_error_by_radius_mm": along,
            "observed_points_mean": float(om.sum(1).mean()),
            "image_size": cloud.image_size,
            **({"pick_reach": args.pick_reach} if args.pick_reach is not None else {}),
            **({"place_fit": args.place_fit} if args.place_fit else {}),
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
