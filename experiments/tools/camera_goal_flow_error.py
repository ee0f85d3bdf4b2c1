"""A bundle's FlowNet on a goal set's (start, final goal) pairs seen by the top camera (issue 17,
docs/camera.md): each start and each goal state rendered and turned into a cloud of at most
1,000 points (`ffan_jax.sim.observe`, the closed loop's `CameraViews`, with the camera each
stage was trained for: 64 px, or 128 px for a FlowNet of 4.2 mm pixels), each observed point
labelled with its material's flow (`ffan_jax.data.camera.surface_flow`), and the flow error
(mm, mean over the observed points) of one FlowNet pass (K = 1, the policy's second pass on an
aligned goal) next to zero flow's. `pick_flow_error_mm` is the error at the observed point
nearest each of the goal's first expert pick vertices (where the policy's place comes from:
place = pick + flow), `pick_offset_mm` that point's distance from its vertex.

Usage: python experiments/tools/camera_goal_flow_error.py CKPT [--goals DIR] [--set aligned]
       [--stages camera_flownet,flownet]

Each stage is the bundle's directory of that name (`camera_flownet`: trained on camera clouds;
`flownet`: the mesh FlowNet, given the clouds on 8-neighbour graphs); one JSON line each.
"""

import argparse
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
from ffan_jax.sim.cloth import ClothConfig
from ffan_jax.sim.observe import cloud_for_pixel


def _flow(model, k: int, o, m, g, n):
    """One FlowNet pass from the padded cloud o (mask m) to the padded goal g (mask n)."""
    go = batch_neighbour_graph(o[None], m[None], k)
    gg = batch_neighbour_graph(g[None], n[None], k)
    mf, nf = m[None].astype(jnp.float32), n[None].astype(jnp.float32)
    return model(go, o[None], g[None], mf, gg, nf)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--set", default="aligned")
    ap.add_argument("--stages", default="camera_flownet,flownet")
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
        pick_e, pick_d = [], []
        for i in range(len(obs)):
            for v in gs.pick_vertex[i, 0]:
                if v < 0:
                    continue
                d = np.linalg.norm(obs[i] - gs.start[i, v], axis=-1)
                d[~om[i]] = np.inf
                j = int(np.argmin(d))
                pick_e.append(e[i, j])
                pick_d.append(d[j])
        row = {
            "stage": stage,
            "set": args.set,
            "goals": len(obs),
            "flow_error_mm": 1000.0 * float(e[om].mean()),
            "zero_flow_mm": zero,
            "pick_flow_error_mm": 1000.0 * float(np.mean(pick_e)),
            "pick_offset_mm": 1000.0 * float(np.mean(pick_d)),
            "observed_points_mean": float(om.sum(1).mean()),
            "image_size": cloud.image_size,
        }
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
