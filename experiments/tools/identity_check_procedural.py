"""`PolicyConfig.keep_identity` measured on procedural folds, none of them a committed goal:
each fold's goal as generated (aligned), and the same goal turned by a random angle in
[-180, 180) deg and moved by up to `--translation` m. The bundle's alignment runs on each, then
the identity check. Printed: how often the check keeps an aligned goal as given, how often it
keeps a turned one (wrongly, when the turn is more than 2 deg off modulo 90), and the turned
goals' share within 2 deg with and without the check.

Usage: python experiments/tools/identity_check_procedural.py CKPT [--samples 40] [--seed 7]
(CKPT holds flownet/ and policy.json, and align_flownet/ when it has one, as checkpoints/ffan.)
"""

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.checkpoints import load_trained
from ffan_jax.data.loader import single_graph
from ffan_jax.data.procedural import ProceduralConfig, procedural_samples
from ffan_jax.policy import PolicyConfig, estimate_alignment, identity_check, iterative_flow
from ffan_jax.sim import ClothConfig, ClothSim
from ffan_jax.train.goal_eval import RANSAC, angle_error_deg

POLICY_FIELDS = (
    "iterations",
    "first_pass",
    "shape_rounds",
    "search_place",
    "shape_static",
    "search_score",
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--translation", type=float, default=0.05, help="m, turned goals' shift")
    args = ap.parse_args()
    if args.samples < 1:
        raise SystemExit(f"error: --samples must be >= 1, got {args.samples}")
    for need in ("flownet", "policy.json"):
        if not os.path.exists(os.path.join(args.ckpt, need)):
            raise SystemExit(f"error: {args.ckpt} has no {need} (a bundle from `ffan bundle`)")
    with open(os.path.join(args.ckpt, "policy.json")) as f:
        bundled = {k: v for k, v in json.load(f).items() if k in POLICY_FIELDS}
    cfg = PolicyConfig(ransac=RANSAC, **bundled)
    n_iter = cfg.iterations
    model, mcfg = load_trained(os.path.join(args.ckpt, "flownet"), "flownet")
    align_dir = os.path.join(args.ckpt, "align_flownet")
    first = load_trained(align_dir, "align_flownet")[0] if os.path.isdir(align_dir) else None
    grid = int(mcfg["data"]["grid"])
    sim = ClothSim(ClothConfig(grid=grid))
    flat, edges = jnp.asarray(sim.flat_positions, jnp.float32), sim.edges
    sim.close()
    g1 = single_graph(edges, grid * grid)
    flow_fn = lambda o, g: model(g1, o[None], g[None])[0]  # noqa: E731
    first_fn = None if first is None else (lambda o, g: first(g1, o[None], g[None])[0])

    @jax.jit
    def one(o, g, k):
        res = estimate_alignment(flow_fn, o, g, k, cfg, first_fn)
        aligned = (g - res.translation) @ res.rotation
        flow = iterative_flow(flow_fn, o, aligned, n_iter)
        keep, _ = identity_check(flow_fn, o, g, aligned, flow, n_iter)
        return res.rotation, keep

    key = jax.random.PRNGKey(args.seed)
    obs, goal = procedural_samples(
        jax.random.split(key, args.samples), flat, grid, ProceduralConfig()
    )
    rng = np.random.default_rng(args.seed)
    kept_aligned, kept_turned, within_fit, within_checked = [], [], [], []
    for i in range(args.samples):
        o, g = obs[i], goal[i]
        _, keep = one(o, g, jax.random.PRNGKey(i))
        kept_aligned.append(bool(keep))
        deg = float(rng.uniform(-180.0, 180.0))
        a = np.deg2rad(deg)
        rot = jnp.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]], jnp.float32)
        c = g[:, :2].mean(0)
        t = jnp.asarray(rng.uniform(-args.translation, args.translation, 2), jnp.float32)
        turned = g.at[:, :2].set((g[:, :2] - c) @ rot.T + c + t)
        r, keep = one(o, turned, jax.random.PRNGKey(10_000 + i))
        err_fit = abs(float(angle_error_deg(np.asarray(r)[None], [deg])[0]))
        err_id = abs(float(angle_error_deg(np.eye(3)[None], [deg])[0]))
        kept_turned.append(bool(keep) and err_id > 2.0)
        within_fit.append(err_fit <= 2.0)
        within_checked.append((err_id if bool(keep) else err_fit) <= 2.0)
        print(
            f"sample {i}: aligned kept {kept_aligned[-1]}; turned {deg:+.1f} deg: fit off "
            f"{err_fit:.2f} deg, kept {bool(keep)}",
            flush=True,
        )
    print(
        json.dumps(
            {
                "samples": args.samples,
                "aligned_kept_pct": 100.0 * float(np.mean(kept_aligned)),
                "turned_wrongly_kept_pct": 100.0 * float(np.mean(kept_turned)),
                "turned_within2_pct_fit": 100.0 * float(np.mean(within_fit)),
                "turned_within2_pct_with_check": 100.0 * float(np.mean(within_checked)),
            }
        )
    )


if __name__ == "__main__":
    main()
