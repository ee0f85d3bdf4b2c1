"""Validation flow error of a trained FlowNet, with and without rotated goals, against the
zero-flow baseline on the same targets.

Usage: python experiments/tools/eval_flownet_val.py runs/small/flownet
"""

import json
import sys

import jax
import jax.numpy as jnp

from ffan_jax.data.loader import load_split
from ffan_jax.train.losses import flow_error_mm
from ffan_jax.train.trainer import _augment, _graph_arrays, _jaxify, load_trained


def main(run_dir: str) -> None:
    model, cfg = load_trained(run_dir, "flownet")
    val = load_split(cfg["data"]["dir"], "val")
    predict = jax.jit(lambda g, o, gl: model(g, o, gl))
    for rotate in (False, True):
        aug = dict(cfg["flownet"]["augment"], rotate=rotate)
        err = zero = weight = 0.0
        for i, b in enumerate(val.batches(8, shuffle=False, drop_last=False)):
            key = jax.random.fold_in(jax.random.PRNGKey(cfg["seed"] + 1), i)
            jb = _jaxify(b)
            goal, flow = _augment(jb, key, val.grid, aug)
            pred = predict(_graph_arrays(b), jb["obs"], goal)
            w = float(b["mask"].sum())
            weight += w
            err += w * float(flow_error_mm(pred, flow, jb["mask"]))
            zero += w * float(flow_error_mm(jnp.zeros_like(flow), flow, jb["mask"]))
        print(json.dumps({"val_goals_rotated": rotate, "flow_error_mm": err / weight,
                          "zero_flow_baseline_mm": zero / weight, "samples": int(weight)}))


if __name__ == "__main__":
    main(sys.argv[1])
