"""What PickNet's 80% target asks: two oracle pickers on a dataset's splits.

PickNet's accuracy counts an argmax pick within 2 cm of a ground-truth pick. The generator's
picks are a cloth corner jittered by up to 2 grid cells 90% of the time, uniform otherwise
(`ffan_jax.data.generate.ActionConfig`), so two oracles bound what simple rules reach:
- the grid corner nearest a true pick (an oracle that always chooses the right corner);
- the vertex with the largest ground-truth flow;
and one rule that needs no pick label, only the flow: the grid corner (of the 4) whose
ground-truth flow is largest. Each corner rule is scored twice: at the corner vertex itself,
and at the vertex one grid cell in from it along both axes ("inner"), which lies within 2 cm
of more of a jittered grasp's vertices.

Usage: python experiments/tools/pick_ceiling.py [--by-step] [DATA_DIR]
(DATA_DIR defaults to the default config's cache; --by-step adds a row per episode step.)
"""

import argparse
import json

import numpy as np

from ffan_jax.data.loader import load_split
from ffan_jax.geometry import corner_ids, inner_corner_ids


def oracle_rates(data_dir: str, split: str, step: int | None = None) -> dict:
    """The three rates on a split (only its samples of episode step `step` when given)."""
    ds = load_split(data_dir, split)
    obs, flow, pv, pick = (np.asarray(ds.arrays[k]) for k in ("obs", "flow", "pick_vertex", "pick"))
    if step is not None:
        m = np.asarray(ds.arrays["step"]) == step
        obs, flow, pv, pick = obs[m], flow[m], pv[m], pick[m]
    g = ds.grid
    corners, inner = corner_ids(g), inner_corner_ids(g)  # inner: one cell in
    corner = maxflow = maxflow_corner = corner_in = maxflow_corner_in = 0
    for i in range(len(obs)):
        true = pick[i][pv[i] >= 0]  # (arms, 3)
        d = np.linalg.norm(obs[i][corners][:, None] - true[None], axis=-1)
        corner += d.min() < 0.02
        corner_in += np.linalg.norm(obs[i][inner][:, None] - true[None], axis=-1).min() < 0.02
        v = np.argmax(np.linalg.norm(flow[i][:, :2], axis=-1))
        maxflow += np.linalg.norm(true - obs[i][v], axis=-1).min() < 0.02
        k = np.argmax(np.linalg.norm(flow[i][corners, :2], axis=-1))
        maxflow_corner += np.linalg.norm(true - obs[i][corners[k]], axis=-1).min() < 0.02
        maxflow_corner_in += np.linalg.norm(true - obs[i][inner[k]], axis=-1).min() < 0.02
    n = len(obs)
    return {
        "split": split,
        **({} if step is None else {"step": step}),
        "samples": n,
        "corner_oracle_within2cm": corner / n,
        "max_flow_vertex_within2cm": maxflow / n,
        "max_flow_corner_within2cm": maxflow_corner / n,
        "corner_oracle_inner_within2cm": corner_in / n,
        "max_flow_corner_inner_within2cm": maxflow_corner_in / n,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir", nargs="?", default=None)
    ap.add_argument("--by-step", action="store_true", help="also a row per episode step")
    args = ap.parse_args()
    data_dir = args.data_dir
    if data_dir is None:
        from ffan_jax.config import load_config
        from ffan_jax.data import cache as data_cache

        data_dir = data_cache.resolve_data_dir(load_config("default"))["data"]["dir"]
    for split in ("train", "val"):
        print(json.dumps(oracle_rates(data_dir, split)))
        if args.by_step:
            steps = np.unique(np.asarray(load_split(data_dir, split).arrays["step"]))
            for s in steps:
                print(json.dumps(oracle_rates(data_dir, split, int(s))))


if __name__ == "__main__":
    main()
