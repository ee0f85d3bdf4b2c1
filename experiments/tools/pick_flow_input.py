"""PickNet's first pick on a dataset split with FlowNet's predicted flow as its input (what it
is trained and validated on) and with the ground-truth flow instead: how much of the pick
error is the flow's. The accuracy is the trainer's: the argmax within 2 cm of a true pick.

Usage: python experiments/tools/pick_flow_input.py CKPT [--split val] [--by-step] [DATA_DIR]
       python experiments/tools/pick_flow_input.py CKPT --procedural 400 [--by-step]
(--by-step: one more row per episode step, 0 being the action from the flat cloth.)
(Two more columns score corner rules at the vertex one grid cell in from a corner along both
axes, the corner's "inner" vertex (`pick_ceiling.py`): the inner vertex of the grid quadrant
of PickNet's predicted-flow pick, PickNet's choice of corner; and that of the corner whose
predicted flow is largest, a rule with no PickNet.)
(CKPT holds flownet/ and picknet/; DATA_DIR defaults to the default config's cached dataset.)
(--policy: one more column, pick 1 of the bundle's own policy without alignment (`ffan-noalign`:
its policy.json's flow average and pick settings, the argmax within 2 cm as above), with
--pick-average / --pick-combine overriding the bundle's; the min_action and pick separation
rules, which may drop arm 2 but never arm 1, do not matter here.)
(--procedural N: N single procedural folds of the 25 x 25 cloth with the grasps that make
them, `procedural_pick_samples` with the default config's fold range and a fixed key, in
place of a dataset split; with --by-step, step 0 is a fold of the flat cloth and step 1 a fold
of a folded one.)
"""

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ffan_jax.checkpoints import load_trained
from ffan_jax.data.loader import batch_graph, load_split
from ffan_jax.geometry import corner_ids, inner_corner_ids
from ffan_jax.models.picknet import picknet1_features
from ffan_jax.sim.folds import flat_cloth_edges


def _procedural(n: int, grid: int = 25):
    """n single procedural folds with their grasps (the default config's fold range)."""
    from ffan_jax.config import load_config
    from ffan_jax.data.procedural import procedural_config, procedural_pick_samples
    from ffan_jax.sim.folds import flat_cloth

    gen = load_config("default")["flownet"]["procedural"]["generator"]
    flat = flat_cloth(grid)
    keys = jax.random.split(jax.random.PRNGKey(2026), n)
    obs, goal, pv, _ = (
        np.asarray(x) for x in procedural_pick_samples(keys, flat, grid, procedural_config(gen))
    )
    steps = (np.abs(obs - flat[None]).max(axis=(1, 2)) > 0).astype(int)  # 0: from flat
    return obs, goal, goal - obs, pv, steps, grid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpt")
    ap.add_argument("data_dir", nargs="?", default=None)
    ap.add_argument("--split", default="val")
    ap.add_argument("--by-step", action="store_true", help="also a row per episode step")
    ap.add_argument("--procedural", type=int, default=0, metavar="N", help="N procedural folds")
    ap.add_argument("--policy", action="store_true", help="also the bundled policy's pick 1")
    ap.add_argument("--pick-average", choices=("none", "half-turn", "mesh"), default=None)
    ap.add_argument("--pick-combine", choices=("mean", "best"), default=None)
    args = ap.parse_args()
    if (args.pick_average or args.pick_combine) and not args.policy:
        raise SystemExit("error: --pick-average and --pick-combine set the --policy column")
    if args.procedural < 0 or (args.procedural and args.data_dir is not None):
        raise SystemExit("error: --procedural takes N >= 1 folds, in place of DATA_DIR")
    data_dir = args.data_dir
    if not args.procedural and data_dir is None:
        from ffan_jax.config import load_config
        from ffan_jax.data import cache as data_cache

        data_dir = data_cache.resolve_data_dir(load_config("default"))["data"]["dir"]
    for stage in ("flownet", "picknet"):
        if not os.path.isdir(os.path.join(args.ckpt, stage)):
            raise SystemExit(f"error: {args.ckpt} has no {stage}/ (a bundle from `ffan bundle`)")
    flownet, _ = load_trained(os.path.join(args.ckpt, "flownet"), "flownet")
    picknets, _ = load_trained(os.path.join(args.ckpt, "picknet"), "picknet")
    if args.procedural:
        obs, goal, flow, pv, steps, grid = _procedural(args.procedural)
        split = "procedural"
    else:
        ds = load_split(data_dir, args.split)
        obs, goal, flow, pv = (
            np.asarray(ds.arrays[k], np.float32 if k != "pick_vertex" else np.int32)
            for k in ("obs", "goal", "flow", "pick_vertex")
        )
        steps, grid, split = np.asarray(ds.arrays["step"]), ds.grid, args.split
    graph = batch_graph(obs[:1], flat_cloth_edges(grid))

    corners, inner = jnp.asarray(corner_ids(grid)), jnp.asarray(inner_corner_ids(grid))

    @jax.jit
    def picks(o, g, f_gt):
        f_pred = flownet(graph, o[None], g[None])[0]
        out = []
        for f in (f_pred, f_gt):
            logits = picknets["picknet1"].logits(graph, picknet1_features(o[None], f[None]))[0]
            out.append(jnp.argmax(logits))
        v = out[0]  # the predicted-flow pick's grid quadrant, and that corner's inner vertex
        quadrant = 2 * (v // grid >= grid / 2) + (v % grid >= grid / 2)
        rule = jnp.argmax(jnp.linalg.norm(f_pred[corners, :2], axis=-1))
        # (4, 3): predicted-flow pick, ground-truth-flow pick, the inner vertex of the predicted
        # pick's quadrant's corner, and that of the corner with the largest predicted flow
        return o[jnp.stack([out[0], out[1], inner[quadrant], inner[rule]])]

    policy_pick = None
    if args.policy:
        from ffan_jax.checkpoints import load_policy

        over = {
            k: v
            for k, v in (("pick_average", args.pick_average), ("pick_combine", args.pick_combine))
            if v is not None
        }
        policy, params, info = load_policy(args.ckpt, "ffan-noalign", **over)
        act = jax.jit(lambda o, g, k: policy(params, o, g, graph, k).pick_vertex[0])
        fields = ("flow_average", "pick_average", "pick_combine")
        policy_info = {k: info["policy"][k] for k in fields}

        def policy_pick(i):
            return obs[i][int(act(obs[i], goal[i], jax.random.PRNGKey(i)))]

    hit = np.zeros((len(obs), 5), bool)
    for i in range(len(obs)):
        p = np.asarray(picks(obs[i], goal[i], flow[i]))
        if policy_pick is not None:
            p = np.concatenate([p, policy_pick(i)[None]])
        true = obs[i][pv[i][pv[i] >= 0]]  # (arms, 3)
        hit[i, : len(p)] = np.linalg.norm(p[:, None] - true[None], axis=-1).min(-1) < 0.02
    groups = [("all", np.ones(len(obs), bool))]
    if args.by_step:
        groups += [(int(s), steps == s) for s in np.unique(steps)]
    for name, m in groups:
        row = {"split": split}
        if name != "all":
            row["step"] = name
        n = int(m.sum())
        row.update(
            samples=n,
            pick1_within2cm_predicted_flow=float(hit[m, 0].mean()),
            pick1_within2cm_gt_flow=float(hit[m, 1].mean()),
            pick1_quadrant_inner_within2cm=float(hit[m, 2].mean()),
            max_predicted_flow_corner_inner_within2cm=float(hit[m, 3].mean()),
        )
        if policy_pick is not None:
            row.update(pick1_within2cm_policy=float(hit[m, 4].mean()), policy=policy_info)
        print(json.dumps(row))


if __name__ == "__main__":
    main()
