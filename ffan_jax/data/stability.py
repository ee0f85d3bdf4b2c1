"""Simulator stability sweep: many random pick-and-place actions from random folded states.

Episodes start flat and take up to `actions_per_episode` actions, so every action after the
first starts from a folded state. Actions alternate between two kinds:
- "data": the fold-data sampler's (corner-biased picks, place towards the centre);
- "uniform": one or two pick vertices drawn uniformly on the cloth and places drawn uniformly
  in the workspace, so that long drags, crossings and drops onto other layers occur too.

Every action ends in one of three statuses, never silently:
- `ok`;
- `diverged`, with `SimulationDiverged`'s reason (NaN, a vertex faster than `max_speed`, or
  cloth through the table). The episode then restarts from flat;
- `invalid`, with the primitive's `ValueError` (e.g. both arms on one vertex).

`ffan sim-sweep` runs it over worker processes; the slow test suite runs 1,000 actions. With a
`shard_dir` (the CLI's default: `FFAN_HOME/sweeps/sweep-HASH`, keyed by the sweep's settings and
simulator) each task's rows are written as it finishes, so a stopped sweep resumes where it
stopped and a longer sweep of the same seed reuses a shorter one's whole tasks.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from ffan_jax.errors import InputError
from ffan_jax.sim.pool import SimPool

__all__ = ["run_sweep", "stability_sweep", "sweep_action", "sweep_key", "sweep_shard_dir"]


def _uniform_action(rng, pos, workspace):
    n = len(pos)
    arms = 2 if rng.random() < 0.7 else 1
    verts = rng.choice(n, size=arms, replace=False)
    pick = np.full((2, 3), np.nan)
    place = np.full((2, 3), np.nan)
    for k, v in enumerate(verts):
        pick[k] = pos[v]
        place[k] = (*rng.uniform(-workspace, workspace, 2), 0.0)
    return pick, place


def _run_chunk(args, stop_before: int | None = None):
    """Run one task's actions; returns its rows. With stop_before=i, stops before action i
    and returns (state before it, pick, place, kind, from_step) instead, to replay it."""
    grid, seed, count, per_episode, overrides = args
    from ffan_jax.data.actions import ActionConfig, sample_action
    from ffan_jax.sim.cloth import ClothConfig, ClothSim, SimulationDiverged

    sim = ClothSim(ClothConfig(grid=grid, **overrides))
    rng = np.random.default_rng(seed)
    acfg = ActionConfig()
    rows = []
    since_reset = per_episode
    for i in range(count):
        if since_reset >= per_episode:
            sim.reset()
            since_reset = 0
        pos = sim.positions()
        kind = "data" if i % 2 == 0 else "uniform"
        if kind == "data":
            _, pick, place = sample_action(rng, pos, grid, acfg)
        else:
            pick, place = _uniform_action(rng, pos, 0.3)
        before = sim.get_state()
        from_step = since_reset
        if i == stop_before:
            sim.close()
            return before, pick, place, kind, from_step
        t0 = time.perf_counter()
        status, reason = "ok", ""
        lowest = np.nan  # the lowest vertex at any physics step; known for completed actions
        slipped = 0  # arms whose grasp let go (ClothConfig.grasp_max_force)
        try:
            res = sim.pick_and_place(pick, place)
            lowest, slipped = res.min_z, int(res.slipped.sum())
        except SimulationDiverged as e:
            status, reason = "diverged", str(e)
            sim.set_state(before)
            since_reset = per_episode  # restart from flat
        except ValueError as e:
            status, reason = "invalid", str(e)
        after = sim.positions()
        rows.append(
            {
                "kind": kind,
                "from_step": from_step,
                "status": status,
                "reason": reason,
                "seconds": time.perf_counter() - t0,
                "finite": bool(np.isfinite(after).all()),
                "min_z": float(after[:, 2].min()),
                "min_z_during": float(lowest),
                "slipped": slipped,
                "max_z": float(after[:, 2].max()),
            }
        )
        since_reset += 1
    sim.close()
    return rows


CHUNK = 20  # actions per task: each task starts flat with its own seed


def _indexed_chunk(item):
    i, task = item
    return i, _run_chunk(task)


def sweep_action(
    index: int,
    *,
    seed: int = 0,
    grid: int = 25,
    actions_per_episode: int = 5,
    sim_overrides: dict | None = None,
):
    """The state before action `index` of `stability_sweep(seed=seed, ...)` with these
    settings, and that action: (state, pick, place, kind, from_step). It reruns the actions
    before it in its task (at most CHUNK - 1), so it takes seconds, not the whole sweep."""
    if isinstance(index, bool) or not isinstance(index, int | np.integer) or index < 0:
        raise InputError(f"index must be an integer >= 0, got {index!r}")
    task = (
        grid,
        seed * 100_000 + index // CHUNK,
        CHUNK,
        actions_per_episode,
        dict(sim_overrides or {}),
    )
    return _run_chunk(task, stop_before=index % CHUNK)


# How far below the table surface (m) a vertex may go at any physics step (issue 15's bound).
DEPTH_LIMIT = 0.003


def depth_counts(rows: list[dict]) -> dict:
    """How deep the completed actions of a sweep went at any physics step (`min_z_during`):
    how many went more than 3 (DEPTH_LIMIT), 5 and 10 mm below the table, and the deepest
    five as (action index, mm)."""
    z = np.array([r["min_z_during"] for r in rows], dtype=float)
    done = np.isfinite(z)
    order = [int(i) for i in np.argsort(np.where(done, z, np.inf))[:5] if done[i]]
    return {
        "completed": int(done.sum()),
        "below_3mm_during": int((z[done] < -DEPTH_LIMIT).sum()),
        "below_5mm_during": int((z[done] < -0.005).sum()),
        "below_10mm_during": int((z[done] < -0.01).sum()),
        "deepest_mm": [(i, round(float(z[i]) * 1000, 1)) for i in order],
    }


def slipped_by_kind(rows: list[dict]) -> dict:
    """How many actions of each kind ("data", "uniform") had a grasp let go
    (`ClothConfig.grasp_max_force`): a data action that slips is a sample the generator drops."""
    out = {"data": 0, "uniform": 0}
    for r in rows:
        out[r["kind"]] = out.get(r["kind"], 0) + int(r.get("slipped", 0) > 0)
    return out


def sweep_key(
    *, grid: int = 25, seed: int = 0, actions_per_episode: int = 5, sim_overrides=None
) -> dict:
    """What a sweep's tasks depend on: its seed, grid, episode length, task size (CHUNK) and
    every simulator setting (the resolved ClothConfig, the MuJoCo version, SIM_REVISION). Not
    the number of actions: task i is the same in every sweep long enough to have it."""
    from ffan_jax.sim.cloth import ClothConfig, simulator_record

    cloth = ClothConfig(grid=grid, **dict(sim_overrides or {}))
    return {
        "seed": seed,
        "grid": grid,
        "actions_per_episode": actions_per_episode,
        "chunk": CHUNK,
        "simulator": simulator_record(cloth),
    }


def sweep_shard_dir(shards: str | None, *, grid: int, seed: int, sim_overrides=None):
    """`ffan sim-sweep --shards`: "cache" -> FFAN_HOME/sweeps/sweep-HASH of the sweep's key,
    "none" (or None) -> None (nothing kept), anything else -> that directory."""
    from ffan_jax.cache import config_hash, ffan_home

    if shards in (None, "none"):
        return None
    if shards == "cache":
        key = sweep_key(grid=grid, seed=seed, sim_overrides=sim_overrides)
        return os.path.join(ffan_home(), "sweeps", f"sweep-{config_hash(key)}")
    return shards


def _open_shards(shard_dir: str, key: dict) -> None:
    """Create shard_dir with the sweep's key, or refuse one made for another sweep."""
    from ffan_jax.cache import config_hash, differing_keys

    os.makedirs(shard_dir, exist_ok=True)
    path = os.path.join(shard_dir, "sweep.json")
    if os.path.exists(path):
        try:
            with open(path) as f:
                have = json.load(f)
        except ValueError as e:
            raise InputError(
                f"{path} is not a sweep's key ({e}); delete {shard_dir} to start the sweep over"
            ) from None
        if have != key:
            diff = differing_keys(have, key) if isinstance(have, dict) else ["(not a dict)"]
            raise InputError(
                f"{shard_dir} holds a sweep with other settings (hash {config_hash(have)}, this "
                f"sweep's {config_hash(key)}; they differ in {diff}); give another shard "
                "directory or delete it"
            )
        return
    _write_json(path, key)


def _write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f)
    os.replace(tmp, path)  # atomic: a stopped sweep leaves whole shards or none


def _load_shard(path: str, n: int):
    """A task's rows, or None when the shard is missing or not whole (then the task reruns)."""
    try:
        with open(path) as f:
            rows = json.load(f)
    except (OSError, ValueError):
        return None
    return rows if isinstance(rows, list) and len(rows) == n else None


def stability_sweep(
    actions: int = 1000,
    *,
    grid: int = 25,
    seed: int = 0,
    workers: int = 1,
    actions_per_episode: int = 5,
    progress=None,
    sim_overrides: dict | None = None,
    shard_dir: str | None = None,
) -> dict:
    """Run the sweep; returns a summary with per-action rows under "rows". `sim_overrides`:
    `ClothConfig` fields other than the grid, to measure a simulator setting on the sweep
    (recorded in the summary).

    The actions are cut into tasks of CHUNK, each with its own seed, so the result does not
    depend on the number of workers. progress(n) is called as each task's n actions finish.
    With `shard_dir`, each task's rows are kept there as task-I-N.json when it finishes and
    tasks already there are read instead of rerun (`resumed_tasks` in the summary); a
    directory made for another sweep (`sweep_key`) is refused, naming both hashes.
    """
    if actions < 1:
        raise InputError(f"actions must be >= 1, got {actions}")
    sizes = [min(CHUNK, actions - k) for k in range(0, actions, CHUNK)]
    overrides = dict(sim_overrides or {})
    if "grid" in overrides:
        raise InputError("sim_overrides: the grid is the sweep's own argument")
    tasks = [
        (grid, seed * 100_000 + i, n, actions_per_episode, overrides) for i, n in enumerate(sizes)
    ]
    t0 = time.perf_counter()
    parts: list = [None] * len(tasks)
    paths = [None] * len(tasks)
    if shard_dir is not None:
        key = sweep_key(
            grid=grid, seed=seed, actions_per_episode=actions_per_episode, sim_overrides=overrides
        )
        _open_shards(shard_dir, key)
        for i, n in enumerate(sizes):
            paths[i] = os.path.join(shard_dir, f"task-{i:05d}-{n}.json")
            parts[i] = _load_shard(paths[i], n)
            if parts[i] is not None and progress is not None:
                progress(n)
    resumed = sum(p is not None for p in parts)
    todo = [i for i, p in enumerate(parts) if p is None]

    def done(i, rows):
        parts[i] = rows
        if paths[i] is not None:
            _write_json(paths[i], rows)
        if progress is not None:
            progress(len(rows))

    workers = max(1, min(workers, len(todo)))
    with SimPool(workers) as pool:
        for i, rows in pool.imap_unordered(_indexed_chunk, [(i, tasks[i]) for i in todo]):
            done(i, rows)
    rows = [r for p in parts for r in p]
    statuses = [r["status"] for r in rows]
    return {
        "actions": len(rows),
        "grid": grid,
        "seed": seed,
        "sim_overrides": overrides,
        "ok": statuses.count("ok"),
        "diverged": statuses.count("diverged"),
        "invalid": statuses.count("invalid"),
        "non_finite_states": sum(not r["finite"] for r in rows),
        "from_folded_state": sum(r["from_step"] > 0 for r in rows),
        "slipped_actions": sum(r["slipped"] > 0 for r in rows),
        "slipped_by_kind": slipped_by_kind(rows),
        "min_z": min(r["min_z"] for r in rows),
        # The lowest vertex at any physics step of any completed action, in m (NaN if none
        # completed); min_z above is the lowest after an action.
        "min_z_during": float(np.nanmin([r["min_z_during"] for r in rows]))
        if any(np.isfinite(r["min_z_during"]) for r in rows)
        else float("nan"),
        "max_z": max(r["max_z"] for r in rows),
        **depth_counts(rows),
        "median_action_seconds": float(np.median([r["seconds"] for r in rows])),
        "wall_seconds": time.perf_counter() - t0,  # this call's (resumed tasks cost nothing)
        "resumed_tasks": resumed,
        "diverged_reasons": sorted({r["reason"] for r in rows if r["status"] == "diverged"}),
        "invalid_reasons": sorted({r["reason"] for r in rows if r["status"] == "invalid"}),
        "rows": rows,
    }


def run_sweep(
    actions: int,
    *,
    grid: int = 25,
    seed: int = 0,
    workers: int = 1,
    sim_overrides: dict | None = None,
    shards: str | None = "cache",
    out: str | None = None,
) -> dict:
    """`ffan sim-sweep`: `stability_sweep` with a progress bar, its task shards where
    `sweep_shard_dir` puts them (so that a rerun resumes), and the result written to `out`."""
    import sys

    from tqdm import tqdm

    if actions < 1:
        raise InputError(f"--actions must be >= 1, got {actions}")
    shard_dir = sweep_shard_dir(shards, grid=grid, seed=seed, sim_overrides=sim_overrides)
    if shard_dir is not None:
        print(f"sim-sweep: task shards in {shard_dir} (rerun to resume)", file=sys.stderr)
    with tqdm(total=actions, desc="sim-sweep", unit="action", file=sys.stderr) as bar:
        res = stability_sweep(
            actions,
            grid=grid,
            seed=seed,
            workers=workers,
            progress=bar.update,
            sim_overrides=sim_overrides,
            shard_dir=shard_dir,
        )
    if out:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as f:
            json.dump(res, f, indent=1)
    return res
