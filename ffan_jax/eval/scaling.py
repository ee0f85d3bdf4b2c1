"""`ffan bench scaling`: how cost grows with data, cloth resolution and RANSAC size.

Three measurements, each the median of `repeats` timed runs after a compile run:
- **epoch**: one epoch of 3DFlowNet train steps (the default model, batch 8, 25 x 25) over
  synthetic clouds, against the dataset size. The time includes batching and graph building.
- **policy**: one jitted FFAN policy call (K = 3, RANSAC M = 4096, re-estimation, both
  PickNets, random weights: the cost does not depend on them) on a g x g cloth, for g from 16
  to 47.
- **ransac**: one in-plane `ransac_align` call on the benchmark scene (`ffan bench ransac`), for
  N points and M hypotheses.

Results go to OUT/scaling.json and a three-panel plot OUT/scaling.png.
"""

from __future__ import annotations

import json
import os
import statistics
import time

import jax
import numpy as np

__all__ = ["bench_scaling"]


def _median_seconds(fn, args: tuple, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _epoch_rows(sizes, repeats):
    import optax
    from flax import nnx

    from ffan_jax.config import load_config
    from ffan_jax.data.generate import SAMPLE_KEYS
    from ffan_jax.data.loader import FoldDataset, batch_graph
    from ffan_jax.models import create_model
    from ffan_jax.sim.cloth import ClothConfig, ClothSim
    from ffan_jax.train.batches import graph_arrays, host_arrays
    from ffan_jax.train.parallel import data_mesh, replicate, shard_batch
    from ffan_jax.train.steps import make_flownet_step

    cfg = load_config("default")
    # The step on dataset samples: an epoch is a pass over stored samples, so the procedural
    # folds the default FlowNet draws in its step are left out here.
    cfg["flownet"] = {**cfg["flownet"], "procedural": None}
    sim = ClothSim(ClothConfig(grid=25))
    edges, flat = sim.edges, sim.positions().astype(np.float32)
    sim.close()
    n = flat.shape[0]
    bs = 8
    mesh = data_mesh(bs)
    model = create_model("flownet", cfg["flownet"]["model"])
    gd, params = nnx.split(model)
    tx = optax.adamw(1e-4)
    opt = tx.init(params)
    step = make_flownet_step(gd, tx, cfg, 25, mesh)
    graph = graph_arrays({"graph": batch_graph(np.zeros((bs // mesh.size, n, 3)), edges)})
    params, opt, graph = replicate((params, opt, graph), mesh)
    rng = np.random.default_rng(0)
    rows = []
    for size in sizes:
        obs = np.repeat(flat[None], size, 0) + rng.normal(0, 0.01, (size, n, 3)).astype(np.float32)
        goal = obs + rng.normal(0, 0.02, (size, n, 3)).astype(np.float32)
        arrays = {
            "obs": obs,
            "goal": goal,
            "flow": goal - obs,
            "pick_vertex": np.tile(np.array([[0, 24]], np.int32), (size, 1)),
            "pick": obs[:, :2],
            "place": goal[:, :2],
            "arms": np.ones((size, 2), bool),
            "episode": np.arange(size, dtype=np.int64),
            "step": np.zeros(size, np.int32),
        }
        ds = FoldDataset({k: arrays[k] for k in SAMPLE_KEYS}, edges, 25, [])

        def epoch(ds, p, o):
            m = None
            for i, b in enumerate(ds.batches(bs, shuffle=True, seed=0)):
                p, o, m = step(p, o, graph, shard_batch(host_arrays(b), mesh), jax.random.key(i))
            return m

        sec = _median_seconds(epoch, (ds, params, opt), repeats)
        rows.append({"samples": size, "epoch_seconds": sec, "samples_per_second": size / sec})
    return rows


def _policy_rows(grids, repeats):
    from ffan_jax.align.ransac import RansacConfig
    from ffan_jax.data.loader import single_graph
    from ffan_jax.eval.bench import random_policy
    from ffan_jax.policy import PolicyConfig
    from ffan_jax.sim.cloth import ClothConfig, ClothSim

    rows = []
    policy, params = random_policy(
        PolicyConfig(iterations=3, ransac=RansacConfig(hypotheses=4096, in_plane=True))
    )
    fn = jax.jit(policy)
    for g in grids:
        sim = ClothSim(ClothConfig(grid=g))
        obs = sim.positions().astype(np.float32)
        graph = single_graph(sim.edges, len(obs))
        sim.close()
        goal = obs.copy()
        goal[: len(obs) // 2, 2] += 0.01
        goal[: len(obs) // 2, :2] *= -1.0
        sec = _median_seconds(fn, (params, obs, goal, graph, jax.random.key(0)), repeats)
        rows.append({"grid": g, "nodes": g * g, "policy_ms": 1000 * sec})
    return rows


def _ransac_rows(points, hypotheses, repeats):
    from ffan_jax.align.bench import make_scene
    from ffan_jax.align.ransac import RansacConfig, ransac_align

    rows = []
    for n in points:
        p, f, _, _ = make_scene(n, seed=0)[:4]
        for m in hypotheses:
            cfg = RansacConfig(hypotheses=m, in_plane=True)
            fn = jax.jit(lambda p, f, k, cfg=cfg: ransac_align(p, f, k, cfg))
            sec = _median_seconds(fn, (p, f, jax.random.key(1)), repeats)
            rows.append({"points": n, "hypotheses": m, "ransac_ms": 1000 * sec})
    return rows


def bench_scaling(
    out: str = "results/scaling",
    sizes=(64, 128, 256, 512),
    grids=(16, 25, 32, 40, 47),
    points=(400, 1600, 2209, 6400),
    hypotheses=(1000, 4096, 10000),
    repeats: int = 3,
) -> dict:
    res = {
        "devices": jax.device_count(),
        "epoch": _epoch_rows(sizes, repeats),
        "policy": _policy_rows(grids, repeats),
        "ransac": _ransac_rows(points, hypotheses, max(repeats, 5)),
    }
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "scaling.json"), "w") as f:
        json.dump(res, f, indent=1)
    res["figure"] = _plot(res, os.path.join(out, "scaling.png"))
    return res


def _plot(res: dict, path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    e = res["epoch"]
    ax[0].plot([r["samples"] for r in e], [r["epoch_seconds"] for r in e], "o-")
    ax[0].set_xlabel("dataset size (samples)")
    ax[0].set_ylabel("seconds per epoch")
    ax[0].set_title(f"3DFlowNet epoch, batch 8, {res['devices']} device(s)", fontsize=9)
    p = res["policy"]
    ax[1].plot([r["nodes"] for r in p], [r["policy_ms"] for r in p], "o-")
    for r in p:
        ax[1].annotate(f"{r['grid']}x{r['grid']}", (r["nodes"], r["policy_ms"]), fontsize=7)
    ax[1].set_xlabel("cloth nodes N")
    ax[1].set_ylabel("ms per policy call")
    ax[1].set_title("FFAN policy (K=3, M=4096)", fontsize=9)
    rs = res["ransac"]
    for n in sorted({r["points"] for r in rs}):
        pts = [r for r in rs if r["points"] == n]
        ms = [r["ransac_ms"] for r in pts]
        ax[2].plot([r["hypotheses"] for r in pts], ms, "o-", label=f"N={n}")
    ax[2].set_xlabel("hypotheses M")
    ax[2].set_ylabel("ms per call")
    ax[2].set_title("in-plane RANSAC", fontsize=9)
    ax[2].legend(fontsize=7)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
