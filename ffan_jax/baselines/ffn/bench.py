"""`ffan bench ffn`: the FFN baseline's rendering and train-step cost.

- **render**: the JAX rasteriser (`ffan_jax.baselines.ffn.raster`) against its reference,
  MuJoCo's depth camera (`ClothSim.render_depth`), on a folded 25 x 25 cloth, timed in the same
  run. Reports
  the median ms of each, their ratio, and the agreement of the two images (cloth-mask IoU and
  the median depth difference on pixels both call cloth).
- **train_step**: one FFN FlowNet train step (forward, backward, Adam) at batch 32, by image
  size, with the 64 px step as the reference ratio; this is why `experiments/ffn.py` uses 64 px.
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["bench_ffn"]


def _median_ms(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def bench_ffn(sizes=(64, 200), train_sizes=(64, 96, 128), repeats: int = 10) -> list[dict]:
    import optax
    from flax import nnx

    from ffan_jax.baselines.ffn.raster import ImageCamera, grid_triangles, rasterize
    from ffan_jax.models import create_model
    from ffan_jax.sim.cloth import ClothConfig, ClothSim

    sim = ClothSim(ClothConfig(grid=25))
    sim.reset()
    p = sim.positions()
    sim.pick_and_place(
        np.array([p[0], p[24]]), np.array([p[0] + [0.1, 0.12, 0], p[24] + [-0.1, 0.12, 0]])
    )
    pos = jnp.asarray(sim.positions(), jnp.float32)
    rows = []
    for size in sizes:
        cam = ImageCamera(size)
        f = jax.jit(
            lambda x, cam=cam: rasterize(cam, x, grid_triangles(25), spacing=sim.cfg.spacing)[0]
        )
        ours = np.asarray(f(pos))
        ref = sim.render_depth(size)
        a, b = ref > 0, ours > 0
        both = a & b
        jax_ms = _median_ms(lambda f=f: f(pos), repeats)
        mj_ms = _median_ms(lambda size=size: sim.render_depth(size), repeats)
        rows.append(
            {
                "bench": "render",
                "size": size,
                "jax_ms": jax_ms,
                "mujoco_ms": mj_ms,
                "ratio_vs_mujoco": mj_ms / jax_ms,
                "mask_iou": float((a & b).sum() / (a | b).sum()),
                "median_depth_diff_mm": float(1000 * np.median(np.abs(ref[both] - ours[both]))),
            }
        )
    sim.close()
    ref_ms = None
    for size in train_sizes:
        model = create_model("ffn_flownet", {"image_size": size})
        gd, params = nnx.split(model)
        tx = optax.adam(1e-3)
        opt = tx.init(params)

        @jax.jit
        def step(params, opt, d, gd=gd, tx=tx):
            def loss(params):
                return jnp.mean(nnx.merge(gd, params)(d, d, 0.65) ** 2)

            g = jax.grad(loss)(params)
            u, opt = tx.update(g, opt, params)
            return optax.apply_updates(params, u), opt

        d = jax.random.uniform(jax.random.key(0), (32, size, size), minval=0.6, maxval=0.65)
        ms = _median_ms(lambda step=step, params=params, opt=opt, d=d: step(params, opt, d), 3)
        ref_ms = ms if ref_ms is None else ref_ms
        rows.append(
            {
                "bench": "train_step",
                "size": size,
                "batch": 32,
                "ms": ms,
                "ratio_vs_64px": ms / ref_ms,
            }
        )
    return rows
