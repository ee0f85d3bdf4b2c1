"""`ffan bench policy`: latency of one jitted FFAN policy call, and vmapped throughput.

Batches are timed two ways: `vmap` over the 16 scenes (one wide computation) and `lax.map`
(one scene at a time inside one jitted call), which keeps each scene's attention in cache.

One call is the full policy: K FlowNet passes, RANSAC with M hypotheses, K passes again on the
aligned goal, PickNet1 and PickNet2 (with `first_pass="search"`, the first two are the rotation
search's candidates; `shape_rounds` adds a flow and a shape registration per round). The
networks are the default experiment's architecture (randomly initialised unless a checkpoint is
given: the cost does not depend on the weights).
Scenes are the hard goal set's goals against the flat start cloth.

`bench_camera_policy` (`ffan bench policy --input camera`) times the policy on camera clouds
(`ffan_jax.policy.camera`): the same scenes rendered by the top camera into clouds of at most
1,000 points, padded to 1,000.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import jax
import numpy as np
from flax import nnx

from ffan_jax.align.ransac import RansacConfig
from ffan_jax.checkpoints import load_policy
from ffan_jax.config import load_config
from ffan_jax.data.goals import load_goal_set
from ffan_jax.data.loader import single_graph
from ffan_jax.errors import InputError
from ffan_jax.models import create_model
from ffan_jax.policy import PolicyConfig, make_policy
from ffan_jax.sim.cloth import ClothConfig, ClothSim

__all__ = ["bench_camera_policy", "bench_policy"]


def random_policy(cfg: PolicyConfig, exp: str = "default"):
    c = load_config(exp)
    flownet = create_model("flownet", c["flownet"]["model"], seed=0)
    pm = c["picknet"]["model"]
    picknets = nnx.Dict(
        {
            "picknet1": create_model("picknet1", pm, seed=1),
            "picknet2": create_model("picknet2", pm, seed=2),
        }
    )
    fgd, fp = nnx.split(flownet)
    pgd, pp = nnx.split(picknets)
    return make_policy({"flownet": fgd, "picknet": pgd}, cfg), {"flownet": fp, "picknet": pp}


def bench_policy(
    ckpt: str | None = None,
    iterations: int | None = None,
    hypotheses: int = 4096,
    batch: int = 16,
    repeats: int = 20,
    goals_dir: str = "datasets/goals",
    first_pass: str | None = None,
    shape_rounds: int | None = None,
    search_place: str | None = None,
    shape_grid: int | None = None,
    search_batch: int | None = None,
) -> dict:
    """iterations, first_pass, shape_rounds, search_place, shape_grid, search_batch: None = the
    checkpoint's policy.json (or the PolicyConfig defaults, K = 3, with random weights). batch:
    scenes per batched call (`vmap` and `lax.map`); 0 times the single call alone (a search
    with many candidates under `vmap` multiplies its memory by the batch)."""
    if batch < 0 or repeats < 1:
        raise InputError(f"need batch >= 0 and repeats >= 1, got {batch} and {repeats}")
    rc = RansacConfig(hypotheses=hypotheses, in_plane=True)
    over = {
        k: v
        for k, v in (
            ("iterations", iterations),
            ("first_pass", first_pass),
            ("shape_rounds", shape_rounds),
            ("search_place", search_place),
            ("shape_grid", shape_grid),
            ("search_batch", search_batch),
        )
        if v is not None
    }
    if ckpt:
        policy, params, info = load_policy(ckpt, "ffan", ransac=rc, **over)
        pcfg = info["policy"]
    else:
        cfg = PolicyConfig(ransac=rc, **over)
        policy, params = random_policy(cfg)
        pcfg = dataclasses.asdict(cfg)
    gs = load_goal_set(f"{goals_dir}/hard.npz")
    n = gs.start.shape[1]
    sim = ClothSim(ClothConfig(grid=gs.grid))
    graph = single_graph(sim.edges, n)
    sim.close()
    obs = gs.start.astype(np.float32)
    goal = gs.final_goals.astype(np.float32)
    one = jax.jit(policy)
    many = jax.jit(jax.vmap(policy, in_axes=(None, 0, 0, None, 0)))
    mapped = jax.jit(
        lambda params, o, g, graph, keys: jax.lax.map(
            lambda a: policy(params, a[0], a[1], graph, a[2]), (o, g, keys)
        )
    )
    idx = np.arange(batch) % len(obs)

    def time_it(fn, make_args):
        jax.block_until_ready(fn(*make_args(0)))
        ts = []
        for i in range(repeats):
            args = make_args(i + 1)
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            ts.append(time.perf_counter() - t0)
        return ts

    t1 = time_it(
        one, lambda i: (params, obs[i % len(obs)], goal[i % len(obs)], graph, jax.random.key(i))
    )
    ms1 = 1e3 * statistics.median(t1)
    msb = msm = None
    if batch:

        def batch_args(i):
            return params, obs[idx], goal[idx], graph, jax.random.split(jax.random.key(i), batch)

        msb = 1e3 * statistics.median(time_it(many, batch_args))
        msm = 1e3 * statistics.median(time_it(mapped, batch_args))
    return {
        "grid": gs.grid,
        "nodes": n,
        "iterations": pcfg["iterations"],
        "first_pass": pcfg["first_pass"],
        "shape_rounds": pcfg["shape_rounds"],
        "shape_grid": pcfg["shape_grid"],
        "search_batch": pcfg["search_batch"],
        "search_place": pcfg["search_place"],
        "search_angles": pcfg["search_angles"],
        "search_score": pcfg["search_score"],
        "flow_average": pcfg["flow_average"],
        "hypotheses": hypotheses,
        "call_ms_median": ms1,
        "call_ms_all": [round(1e3 * x, 2) for x in t1],
        "target_ms": 100.0,
        "batch": batch,
        "batch_ms_median": msb,
        "scenes_per_second": batch / (msb / 1e3) if batch else None,
        "map_batch_ms_median": msm,
        "map_scenes_per_second": batch / (msm / 1e3) if batch else None,
        "scenes_per_second_single": 1e3 / ms1,
        "weights": ckpt or "random (default architecture)",
        "device": jax.devices()[0].platform,
    }


def bench_camera_policy(
    ckpt: str | None = None,
    repeats: int = 20,
    goals_dir: str = "datasets/goals",
    overrides: dict | None = None,
) -> dict:
    """Median ms of one jitted camera-input policy call (see the module docstring); overrides:
    camera policy settings over the checkpoint's (`ffan_jax.checkpoints.CAMERA_POLICY_FIELDS`)."""
    from ffan_jax.eval.closed_loop import CameraViews
    from ffan_jax.policy.camera import make_camera_policy
    from ffan_jax.sim.observe import CloudConfig

    if repeats < 1:
        raise InputError(f"need repeats >= 1, got {repeats}")
    settings = {}
    if ckpt:
        policy, params, info = load_policy(ckpt, "ffan-camera", **(overrides or {}))
        cloud = CloudConfig(**info["cloud"])
        p = info["policy"]
        settings = {
            "flow_stage": info["flow_stage"],
            **{
                k: p[k]
                for k in (
                    "iterations",
                    "first_pass",
                    "search_angles",
                    "search_place",
                    "search_points",
                    "shape_rounds",
                    "shape_grid",
                    "search_batch",
                    "fit_turns",
                    "pick_reach",
                    "place_fit",
                )
            },
        }
    else:
        if overrides:
            raise InputError("camera policy settings need a checkpoint (--ckpt)")
        c = load_config("default")
        nets = {
            "flownet": create_model("flownet", c["flownet"]["model"], seed=0),
            "picknet": nnx.Dict(
                {
                    "picknet1": create_model("picknet1", c["picknet"]["model"], seed=1),
                    "picknet2": create_model("picknet2", c["picknet"]["model"], seed=2),
                }
            ),
        }
        split = {k: nnx.split(v) for k, v in nets.items()}
        policy = make_camera_policy({k: v[0] for k, v in split.items()})
        params = {k: v[1] for k, v in split.items()}
        cloud = CloudConfig()
    gs = load_goal_set(f"{goals_dir}/hard.npz")
    views = CameraViews(ClothConfig(grid=gs.grid), cloud)
    obs, obs_mask = views.clouds(gs.start[:4])
    goal, goal_mask = views.clouds(gs.final_goals[:4])
    one = jax.jit(policy)

    def call(i):
        j = i % len(obs)
        return one(params, obs[j], obs_mask[j], goal[j], goal_mask[j], jax.random.key(i))

    jax.block_until_ready(call(0))
    ts = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(call(i + 1))
        ts.append(time.perf_counter() - t0)
    ms = 1e3 * statistics.median(ts)
    return {
        "input": "camera",
        "points": cloud.max_points,
        "observed_points": [int(m.sum()) for m in obs_mask],
        "call_ms_median": ms,
        "call_ms_all": [round(1e3 * x, 2) for x in ts],
        "target_ms": 100.0,
        "ratio_to_target": ms / 100.0,
        "weights": ckpt or "random (default architecture)",
        **settings,
        "device": jax.devices()[0].platform,
    }
