"""Data-generation benchmark: samples/s with all local cores against one core, same run.

The reference is the same generator on one worker, measured in the same call, so the printed
ratio is the parallel speed-up; the target (10,000 samples in 3 hours = 0.93 samples/s) is
printed beside the measured rate. First actions (from flat) and later ones (from folded states)
are timed separately, as physics seconds per action inside the workers.

With simulator overrides (`ffan bench data --set FIELD=V`, `--legacy`; a lever of issue 15,
item 3) the data is made under them, and the defaults are measured on as many workers in the
same call, so `ratio_vs_defaults` is the lever's speed-up of the whole generator.
"""

from __future__ import annotations

import dataclasses
import glob
import os
import tempfile
import time

from ffan_jax.data.generate import DataConfig, generate
from ffan_jax.errors import InputError

TARGET_SAMPLES_PER_SECOND = 10_000 / (3 * 3600)


def _run(cfg: DataConfig, workers: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        tot = generate(cfg, d, splits=("train",), workers=workers)
        wall = time.perf_counter() - t0
        size = sum(os.path.getsize(p) for p in glob.glob(os.path.join(d, "*.npz")))
    tot["wall"] = wall
    tot["bytes"] = size
    return tot


def bench_data(
    episodes: int = 8,
    workers: int | None = None,
    seed: int = 1234,
    sim_overrides: dict | None = None,
) -> dict:
    """Samples/s of the data generator on `workers` processes (all cores by default) against one
    worker, and against the defaults on `workers` when `sim_overrides` (ClothConfig fields) are
    given; the DataConfig refuses an unknown or bad field before anything runs."""
    if episodes < 1:
        raise InputError(f"episodes must be at least 1, got {episodes}")
    workers = workers or os.cpu_count() or 1
    sim = dict(sim_overrides or {})
    cfg = DataConfig(
        seed=seed,
        episodes={"train": episodes, "val": 0, "test": 0},
        episodes_per_shard=max(1, episodes // (2 * workers)),
        sim=sim,
    )
    par = _run(cfg, workers)
    ref = _run(cfg, 1)
    rate = par["samples"] / par["wall"]
    ref_rate = ref["samples"] / ref["wall"]
    bytes_per_sample = par["bytes"] / par["samples"]
    row = {
        "workers": workers,
        "episodes": episodes,
        "samples": par["samples"],
        "samples_per_second": rate,
        "reference_one_worker_samples_per_second": ref_rate,
        "speedup_vs_one_worker": rate / ref_rate,
        "target_samples_per_second": TARGET_SAMPLES_PER_SECOND,
        "ratio_to_target": rate / TARGET_SAMPLES_PER_SECOND,
        "first_action_seconds": ref.get("first_seconds", 0.0) / max(1, ref.get("first_count", 0)),
        "later_action_seconds": ref.get("later_seconds", 0.0) / max(1, ref.get("later_count", 0)),
        "first_actions": ref.get("first_count", 0),
        "later_actions": ref.get("later_count", 0),
        "hours_for_10k_samples": 10_000 / rate / 3600,
        "bytes_per_sample": bytes_per_sample,
        "gb_for_10k_samples": bytes_per_sample * 10_000 / 1e9,
        "diverged": par.get("diverged", 0),
        "slipped": par.get("slipped", 0),
    }
    if sim:
        # The same episodes under the defaults, on as many workers: the lever's own speed-up.
        # A lever changes the actions' outcomes, so the sample counts may differ; rates compare.
        base = _run(dataclasses.replace(cfg, sim={}), workers)
        base_rate = base["samples"] / base["wall"]
        row.update(
            sim={k: list(v) if isinstance(v, tuple) else v for k, v in sim.items()},
            defaults_samples=base["samples"],
            defaults_samples_per_second=base_rate,
            ratio_vs_defaults=rate / base_rate,
        )
    return row


PROCEDURAL_TARGET_SAMPLES_PER_SECOND = 10_000


def bench_procedural(
    batch_size: int = 1024,
    repeats: int = 20,
    grid: int = 25,
    rotate_fraction: float | None = None,
    reference: bool = True,
) -> dict:
    """Procedural folds per second (`ffan_jax.data.procedural`, default mixture, jitted, on all
    local cores), median over `repeats` timed batches after compilation. The reference is the
    simulator's data generator on one worker, measured in the same call (one episode); the
    ratio against the 10,000 samples/s target is printed beside it."""
    import jax
    import numpy as np

    from ffan_jax.data.procedural import ProceduralConfig, procedural_batch
    from ffan_jax.sim.folds import flat_cloth

    cfg = ProceduralConfig()
    if rotate_fraction is not None:
        cfg = dataclasses.replace(cfg, rotate_fraction=rotate_fraction)
    flat = jax.numpy.asarray(flat_cloth(grid))

    def one(i):
        out = procedural_batch(
            jax.random.PRNGKey(i), flat, batch_size=batch_size, grid=grid, cfg=cfg
        )
        jax.block_until_ready(out)

    t0 = time.perf_counter()
    one(0)
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        one(i + 1)
        times.append(time.perf_counter() - t0)
    rate = batch_size / float(np.median(times))
    row = {
        "grid": grid,
        "batch_size": batch_size,
        "rotate_fraction": cfg.rotate_fraction,
        "repeats": repeats,
        "compile_seconds": compile_s,
        "samples_per_second": rate,
        "samples_per_second_min": batch_size / max(times),
        "samples_per_second_max": batch_size / min(times),
        "target_samples_per_second": PROCEDURAL_TARGET_SAMPLES_PER_SECOND,
        "ratio_to_target": rate / PROCEDURAL_TARGET_SAMPLES_PER_SECOND,
    }
    if reference:
        ref = _run(DataConfig(seed=1234, grid=grid, episodes={"train": 1, "val": 0, "test": 0}), 1)
        ref_rate = ref["samples"] / ref["wall"]
        row["reference_simulator_samples_per_second"] = ref_rate
        row["speedup_vs_simulator"] = rate / ref_rate
    return row
