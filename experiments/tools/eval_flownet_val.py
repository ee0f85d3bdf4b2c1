"""Validation flow error of a trained FlowNet, with aligned and rotated (+-180 deg) goals,
against the zero-flow baseline on the same targets, for K = 1..4 iterations of Alg. 1.

Usage: python experiments/tools/eval_flownet_val.py runs/bundled/flownet [--k 1,2,3,4]
"""

import argparse
import json

import jax
import jax.numpy as jnp

from ffan_jax.data.loader import load_split
from ffan_jax.policy import iterative_flow
from ffan_jax.train.losses import flow_error_mm
from ffan_jax.train.trainer import _augment, _graph_arrays, _jaxify, load_trained


def main(run_dir: str, ks: list[int]) -> None:
    model, cfg = load_trained(run_dir, "flownet")
    val = load_split(cfg["data"]["dir"], "val")
    for rotate in (False, True):
        aug = dict(cfg["flownet"]["augment"], rotate=rotate, aligned_fraction=0.0)
        for k in ks:

            @jax.jit
            def predict(g, o, gl, k=k):
                return iterative_flow(lambda a, b: model(g, a, b), o, gl, k)

            err = zero = weight = 0.0
            for i, b in enumerate(val.batches(8, shuffle=False, drop_last=False)):
                key = jax.random.fold_in(jax.random.PRNGKey(cfg["seed"] + 1), i)
                jb = _jaxify(b)
                keys = jax.random.split(key, jb["obs"].shape[0])
                goal, flow = _augment(jb, keys, val.grid, aug)
                pred = predict(_graph_arrays(b), jb["obs"], goal)
                w = float(b["mask"].sum())
                weight += w
                err += w * float(flow_error_mm(pred, flow, jb["mask"]))
                zero += w * float(flow_error_mm(jnp.zeros_like(flow), flow, jb["mask"]))
            print(json.dumps({"val_goals_rotated": rotate, "iterations": k,
                              "flow_error_mm": err / weight,
                              "zero_flow_baseline_mm": zero / weight, "samples": int(weight)}),
                  flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--k", default="1,2,3,4")
    a = ap.parse_args()
    main(a.run_dir, [int(x) for x in a.k.split(",")])
