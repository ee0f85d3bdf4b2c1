"""Closed-loop evaluation: run a policy against a goal set in the simulator and score it.

For every goal: reset to its start state, then for each sub-goal observe the cloth, ask the
policy for one action and execute it. The final cloth is scored against the final goal by both
metrics of `ffan_jax.eval.metrics` (particle distance and the alignment-invariant distance).

Goals advance in lockstep: at each step one jitted policy call (`lax.map` over scenes) serves
every goal still running, and the simulator work of that step is spread over a pool of worker
processes (`ffan_jax.sim.pool`, one `ClothSim` each), so all local cores are used. The policy
comes from `ffan_jax.checkpoints.load_policy`; the outputs are written by `ffan_jax.eval.report`.

An action that cannot be executed is recorded, never hidden: `noop` (the policy dropped both
arms), `invalid` (the simulator rejected it, with the reason) or `diverged` (the physics blew
up; the cloth keeps its state from before the action).
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from collections.abc import Callable

import jax
import numpy as np

from ffan_jax.checkpoints import load_policy
from ffan_jax.data.goals import GOAL_SETS, load_goal_set, subset
from ffan_jax.data.loader import single_graph
from ffan_jax.errors import InputError
from ffan_jax.eval.metrics import aligned_distance, particle_distance
from ffan_jax.eval.report import EvalResult, row_stats
from ffan_jax.sim.cloth import ClothConfig, SimulationDiverged
from ffan_jax.sim.folds import flat_cloth_edges
from ffan_jax.sim.observe import CloudConfig, border_pixels, depth_to_cloud, pad_cloud
from ffan_jax.sim.pool import SimPool, worker_sim

__all__ = ["evaluate"]


def _sim_step(task):
    """(cloth config, state or start positions, pick, place) -> (state, positions, status,
    reason), on this worker's simulator."""
    cfg, state, start, pick, place = task
    sim = worker_sim(cfg)
    if state is None:
        sim.reset(start)
    else:
        sim.set_state(state)
    if pick is None:
        return sim.get_state(), sim.positions(), "noop", ""
    before = sim.get_state()
    w = sim.cfg.workspace
    place = place.copy()
    place[:, :2] = np.clip(place[:, :2], -w, w)  # a place off the table lands at its edge
    try:
        sim.pick_and_place(pick, place)
        status, reason = "ok", ""
    except SimulationDiverged as e:
        sim.set_state(before)
        status, reason = "diverged", str(e)
    except ValueError as e:
        sim.set_state(before)
        status, reason = "invalid", str(e)
    return sim.get_state(), sim.positions(), status, reason


class CameraViews:
    """Mesh states seen by the top camera: padded clouds and masks (`ffan_jax.sim.observe`),
    rendered on a simulator of this process. `border` holds, for the states of the last
    `clouds` call, how many of each depth image's outermost pixels saw the cloth
    (`border_pixels`: > 0, the cloth may run out of view)."""

    def __init__(self, cloth: ClothConfig, cfg: CloudConfig):
        from ffan_jax.sim.cloth import ClothSim

        self.sim, self.cfg = ClothSim(cloth), cfg
        self.border: list[int] = []

    def clouds(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, N, 3) mesh states -> (G, max_points, 3) clouds, (G, max_points) masks."""
        out, self.border = [], []
        camera, inflation = self.sim.camera(self.cfg.image_size), self.sim.cfg.radius
        for x in states:
            self.sim.reset(x)
            depth = self.sim.render_depth(self.cfg.image_size)
            self.border.append(border_pixels(depth, camera, self.cfg, surface_offset=inflation))
            cloud = depth_to_cloud(depth, camera, self.cfg, surface_offset=inflation)
            out.append(pad_cloud(cloud, self.cfg.max_points))
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])

    def exact_goals(self, states: np.ndarray, goals: np.ndarray, grid: int):
        """The observation clouds of `states` and, as the goal, each observed point moved by
        its exact flow to the goal state (`ffan_jax.data.camera.surface_flow`), index-matched
        with the same mask: ((cloud, mask), (goal cloud, mask)), the oracle's input."""
        from ffan_jax.data.camera import surface_flow

        cloud, mask = self.clouds(states)
        moved = cloud.copy()
        for i, (m, x, g) in enumerate(zip(mask, states, goals, strict=True)):
            flow, _ = surface_flow(cloud[i, m], x.astype(np.float64), g.astype(np.float64), grid)
            moved[i, m] = cloud[i, m] + flow
        return (cloud, mask), (moved, mask.copy())


def evaluate(
    set_name: str,
    ckpt_dir: str,
    method: str = "ffan",
    *,
    goals_dir: str = "datasets/goals",
    workers: int | None = None,
    limit: int | None = None,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    policy_overrides: dict | None = None,
    shard_index: int = 0,
    num_shards: int = 1,
    goal_camera: dict | None = None,
) -> EvalResult:
    """Run `method` from the checkpoint at `ckpt_dir` on one goal set (see module docstring).

    goal_camera (camera input only): the goal seen by another top camera than the
    observation, {"height": m above the table, "image_size": px}, either optional (the
    observation's camera's by default): a goal captured at another time by another camera.

    progress(n) is called with the number of goal-steps finished after each step.
    shard_index / num_shards: evaluate only goals g with g % num_shards == shard_index (of the
    first `limit`), for splitting a set across machines; `merge_results` joins the parts.
    """
    if set_name not in GOAL_SETS:
        raise InputError(f"unknown goal set {set_name!r}; choose from {list(GOAL_SETS)}")
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise InputError(f"need 0 <= shard-index < num-shards, got {shard_index}/{num_shards}")
    gs = load_goal_set(os.path.join(goals_dir, f"{set_name}.npz"))
    total = len(gs.names) if limit is None else min(limit, len(gs.names))
    goal_ids = np.arange(total)[shard_index::num_shards]
    all_steps = gs.num_steps[:total]  # the whole set's, so a shard draws the whole run's keys
    gs = subset(gs, goal_ids)
    policy, params, info = load_policy(ckpt_dir, method, **(policy_overrides or {}))
    if info["grid"] != gs.grid:
        raise InputError(
            f"checkpoint {ckpt_dir} was trained on a {info['grid']}x{info['grid']} cloth but "
            f"goal set {set_name} is {gs.grid}x{gs.grid}"
        )
    g_count = len(gs.names)
    if g_count < 1:
        raise InputError("no goals to evaluate (limit < 1, or more shards than goals)")
    n = gs.start.shape[1]
    # A method may grasp at its pick points rather than at the nearest vertex (`grasp_at`).
    cloth = ClothConfig(grid=gs.grid, grasp_at=info.get("grasp_at", "vertex"))
    graph = single_graph(flat_cloth_edges(gs.grid), n)  # the mesh the networks run on
    # lax.map, not vmap, over the goals of a step: on a CPU one scene's attention fits in cache
    # and a vmapped batch does not (`ffan bench policy`: 16 scenes in 734 ms vmapped, 591 mapped).
    camera = info.get("input") == "camera"
    if goal_camera is not None and not camera:
        raise InputError(f"goal_camera is for camera input; {method} takes the mesh")
    exact = info.get("goal_input") == "exact-flow"  # the oracle: goal = obs + exact flow
    if exact and goal_camera:
        raise InputError(f"{method} sees no goal cloud: it takes no goal_camera")
    if camera:  # the policy sees clouds from the top camera: obs and goal rendered each step
        views = CameraViews(cloth, CloudConfig(**info["cloud"]))
        goal_views = views
        if goal_camera:
            unknown = sorted(set(goal_camera) - {"height", "image_size"})
            if unknown:
                raise InputError(f"unknown goal_camera fields {unknown}: height, image_size")
            height = float(goal_camera.get("height", cloth.camera_height))
            if not 0.2 <= height <= 3.0:
                raise InputError(f"goal camera height must be in [0.2, 3] m, got {height}")
            goal_cloth = dataclasses.replace(cloth, camera_height=height)
            size = int(goal_camera.get("image_size", info["cloud"]["image_size"]))
            goal_cloud = CloudConfig(**{**info["cloud"], "image_size": size})
            goal_views = CameraViews(goal_cloth, goal_cloud)
            info = {**info, "goal_camera": {"height": height, "image_size": size}}

        def one(params, a, graph):  # a = ((obs, obs_mask), (goal, goal_mask), key)
            return policy(params, a[0][0], a[0][1], a[1][0], a[1][1], a[2])
    else:

        def one(params, a, graph):
            return policy(params, a[0], a[1], graph, a[2])

    batched = jax.jit(
        lambda params, obs, goal, graph, keys: jax.lax.map(
            lambda a: one(params, a, graph), (obs, goal, keys)
        )
    )

    workers = workers or os.cpu_count() or 1
    workers = max(1, min(workers, g_count))
    states = [None] * g_count
    positions = gs.start[:g_count].astype(np.float64)
    steps_taken = np.zeros(g_count, np.int32)
    log = [[] for _ in range(g_count)]
    policy_seconds = 0.0
    sim_seconds = 0.0
    # Per goal, the most cloth pixels on a camera image's border (goal, observation): > 0, the
    # policy saw a cloud that may run out of view.
    border = np.zeros((g_count, 2), np.int64)
    key = jax.random.key(seed)
    with SimPool(workers, cloth) as pool:
        for s in range(int(gs.num_steps[:g_count].max())):
            live = np.flatnonzero(gs.num_steps[:g_count] > s)
            obs = positions[live].astype(np.float32)
            goal = gs.goals[live, s].astype(np.float32)
            if camera and exact:
                obs, goal = views.exact_goals(obs, goal, gs.grid)
            elif camera:
                obs = views.clouds(obs)
                obs_border = views.border  # before the goal's views (often the same object)
                goal = goal_views.clouds(goal)
                seen = np.stack([goal_views.border, obs_border], 1)
                border[live] = np.maximum(border[live], seen)
            # A goal's key is the one it gets in an unsharded run: shards give the same result.
            full_live = np.flatnonzero(all_steps > s)
            keys = jax.random.split(jax.random.fold_in(key, s), len(full_live))
            keys = keys[np.searchsorted(full_live, goal_ids[live])]
            t0 = time.perf_counter()
            act = jax.device_get(batched(params, obs, goal, graph, keys))
            policy_seconds += time.perf_counter() - t0
            tasks = []
            for j, g in enumerate(live):
                arms = act.arms[j]
                if arms.any():
                    tasks.append((cloth, states[g], positions[g], act.pick[j], act.place[j]))
                else:
                    tasks.append((cloth, states[g], positions[g], None, None))
            t0 = time.perf_counter()
            out = pool.map(_sim_step, tasks)
            sim_seconds += time.perf_counter() - t0
            for j, g in enumerate(live):
                states[g], positions[g], status, reason = out[j]
                steps_taken[g] += 1
                rot = act.rotation[j]
                log[g].append(
                    {
                        "status": status,
                        "reason": reason,
                        "arms": int(act.arms[j].sum()),
                        "rotation_deg": float(np.degrees(np.arctan2(rot[1, 0], rot[0, 0]))),
                        "inliers": int(act.inliers[j]),
                    }
                )
            if progress is not None:
                progress(len(live))

    finals = gs.final_goals[:g_count]
    rows = []
    for g in range(g_count):
        pd = float(particle_distance(positions[g], finals[g]))
        ad = float(aligned_distance(positions[g], finals[g], gs.grid))
        # The same metrics with no action at all: what the policy must beat.
        start = gs.start[g].astype(np.float64)
        pd0 = float(particle_distance(start, finals[g]))
        ad0 = float(aligned_distance(start, finals[g], gs.grid))
        statuses = [e["status"] for e in log[g]]
        rows.append(
            {
                "goal": str(gs.names[g]),
                "goal_index": int(goal_ids[g]),
                "steps": int(steps_taken[g]),
                "particle_mm": pd,
                "aligned_mm": ad,
                "no_action_particle_mm": pd0,
                "no_action_aligned_mm": ad0,
                "goal_rotation_deg": float(gs.rotation_deg[g]),
                "est_rotation_deg": log[g][0]["rotation_deg"],
                "inliers": log[g][0]["inliers"],
                "arms": ";".join(str(e["arms"]) for e in log[g]),
                "status": ";".join(statuses),
                "reason": " | ".join(e["reason"] for e in log[g] if e["reason"]),
            }
        )
    cut = {
        side: {str(gs.names[g]): int(border[g, i]) for g in np.flatnonzero(border[:, i])}
        for i, side in enumerate(("goals", "observations"))
    }
    if camera and (cut["goals"] or cut["observations"]):
        warnings.warn(
            f"{set_name}: the cloth reaches the camera image's border in {len(cut['goals'])} "
            f"goals' and {len(cut['observations'])} observations' views (it may run out of "
            f"view; a higher camera sees it all, e.g. ffan eval --goal-camera-height): "
            f"summary.json's camera_border_px names them",
            stacklevel=2,
        )
    summary = {
        "set": set_name,
        "method": method,
        **row_stats(rows),
        "shard": [shard_index, num_shards],
        "policy_seconds": policy_seconds,
        "sim_seconds": sim_seconds,
        "workers": workers,
        "seed": seed,
        **({"camera_border_px": cut} if camera else {}),
        **info,
    }
    return EvalResult(set_name, rows, summary, positions, gs)


# ---------------------------------------------------------------------------- outputs
