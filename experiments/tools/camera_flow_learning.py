"""How far a small FlowNet learns camera-like clouds of procedural folds (issue 17, docs/camera.md).

Usage: python experiments/tools/camera_flow_learning.py [--steps 300] [--grid 10] [--points 128]

Trains the width-32 FlowNet of `tests/test_camera.py` (edge features, 6 neighbours) with Adam
at 3e-3 on `ffan_jax.train.camera` batches of 8, and prints the validation error (32 fixed
samples) against zero flow every 100 steps, one JSON object per line.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from ffan_jax.models import create_model
from ffan_jax.sim.folds import flat_cloth
from ffan_jax.train.camera import (
    CameraSamples,
    camera_batch,
    camera_flow_error,
    make_camera_flownet_step,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--grid", type=int, default=10)
    ap.add_argument("--points", type=int, default=128, help="per cloud, observation and goal")
    args = ap.parse_args()
    cfg = CameraSamples(grid=args.grid, n_obs=args.points, n_goal=args.points, k=6)
    flat = flat_cloth(args.grid)
    gd, params = nnx.split(
        create_model("flownet", {"width": 32, "heads": 4, "edge_features": True})
    )
    tx = optax.adam(3e-3)
    opt = tx.init(params)
    step = make_camera_flownet_step(gd, tx, flat, cfg, 8)
    val = camera_batch(jax.random.split(jax.random.key(99), 32), jnp.asarray(flat), cfg)
    ev = jax.jit(lambda p: camera_flow_error(nnx.merge(gd, p), val, cfg.k))
    m = val["obs_mask"].astype(jnp.float32)
    zero = float(1000 * jnp.sum(jnp.linalg.norm(val["flow"], axis=-1) * m) / jnp.sum(m))
    print(json.dumps({"step": 0, "val_flow_error_mm": float(ev(params)), "zero_flow_mm": zero}))
    t0 = time.perf_counter()
    for i in range(args.steps):
        params, opt, _ = step(params, opt, jax.random.key(i))
        if (i + 1) % 100 == 0 or i + 1 == args.steps:
            row = {"step": i + 1, "val_flow_error_mm": float(ev(params)), "zero_flow_mm": zero}
            print(json.dumps({**row, "seconds": round(time.perf_counter() - t0, 1)}), flush=True)


if __name__ == "__main__":
    main()
