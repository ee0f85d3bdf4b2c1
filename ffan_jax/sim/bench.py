"""Simulator benchmark: half folds from flat, timed, against a reference configuration.

The reference is the straightforward configuration (docs/simulator.md: 4 ms steps, pyramidal
cones, MuJoCo's default solver tolerance and contact impedance), run in the same process so the
ratio is measured on the same machine at the same time. Prints one JSON object per configuration.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import statistics
import time

import numpy as np

from ffan_jax.errors import InputError
from ffan_jax.sim.cloth import ClothConfig, ClothSim
from ffan_jax.sim.folds import half_fold_action


def reference_config(grid: int, self_collision: bool = True) -> ClothConfig:
    """The straightforward settings: 4 ms steps, pyramidal cones, a tight CG tolerance and
    MuJoCo's default impedance everywhere (docs/simulator.md, the reference of `ffan bench sim`)."""
    return ClothConfig(
        grid=grid,
        self_collision=self_collision,
        timestep=0.004,
        cone="pyramidal",
        solver_iterations=100,
        solver_tolerance=1e-8,
        solimp=(0.9, 0.95, 0.001),
        edge_solimp=(0.9, 0.95, 0.001),
        settle_speed=0.02,
    )


def time_half_fold(cfg: ClothConfig, sim: ClothSim | None = None) -> dict:
    """One half fold from flat: wall seconds, physics steps and the corner landing errors."""
    sim = sim or ClothSim(cfg)
    sim.reset()
    flat = sim.positions()
    pick, place = half_fold_action(cfg.grid)
    t0 = time.perf_counter()
    res = sim.pick_and_place(pick, place)
    wall = time.perf_counter() - t0
    x = sim.positions()
    err = np.linalg.norm(x[pick] - flat[place], axis=1)
    return {"seconds": wall, "steps": res.steps, "corner_error_mm": (err * 1000).tolist()}


def _fold_worker(args) -> float:
    cfg, count = args
    sim = ClothSim(cfg)
    for _ in range(count):
        time_half_fold(cfg, sim)
    return float(count)


def folds_per_second(cfg: ClothConfig, workers: int, folds_per_worker: int = 2) -> float:
    """Throughput of independent half folds over a process pool of `workers`."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        # Warm the pool (imports, model compile) before timing.
        pool.map(_fold_worker, [(cfg, 0)] * workers)
        t0 = time.perf_counter()
        done = sum(pool.map(_fold_worker, [(cfg, folds_per_worker)] * workers))
        return done / (time.perf_counter() - t0)


def bench_sim(
    grids=(25, 47),
    repeats: int = 3,
    workers: int | None = None,
    self_collision=(True,),
    reference: bool = True,
    progress=None,
    sim_overrides: dict | None = None,
):
    """Yield one result dict per (grid, self_collision). `sim_overrides`: other `ClothConfig`
    fields for the folds measured (not the reference's), recorded in each row."""
    workers = workers or os.cpu_count() or 1
    overrides = dict(sim_overrides or {})
    if {"grid", "self_collision"} & set(overrides):
        raise InputError("sim_overrides: the grid and self_collision are the bench's own arguments")
    for grid in grids:
        for sc in self_collision:
            cfg = ClothConfig(grid=grid, self_collision=sc, **overrides)
            sim = ClothSim(cfg)
            runs = []
            for _ in range(repeats):
                runs.append(time_half_fold(cfg, sim))
                if progress:
                    progress()
            secs = [r["seconds"] for r in runs]
            steps = [r["steps"] for r in runs]
            rates = [st / s for st, s in zip(steps, secs, strict=True)]
            out = {
                "grid": grid,
                "self_collision": sc,
                **({"sim_overrides": overrides} if overrides else {}),
                "fold_seconds": statistics.median(secs),
                "fold_seconds_all": [round(s, 3) for s in secs],
                "steps_per_second": statistics.median(rates),
                "steps_per_fold": statistics.median(steps),
                "corner_error_mm_max": max(max(r["corner_error_mm"]) for r in runs),
                "workers": workers,
                "folds_per_second": folds_per_second(cfg, workers),
            }
            if reference:
                ref = time_half_fold(reference_config(grid, sc))
                out["reference_fold_seconds"] = ref["seconds"]
                out["reference_corner_error_mm_max"] = max(ref["corner_error_mm"])
                out["speedup_vs_reference"] = ref["seconds"] / out["fold_seconds"]
            if progress:
                progress()
            yield out
