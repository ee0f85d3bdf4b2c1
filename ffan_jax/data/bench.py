"""Data-generation benchmark: samples/s with all local cores against one core, same run.

The reference is the same generator on one worker, measured in the same call, so the printed
ratio is the parallel speed-up; the target (10,000 samples in 3 hours = 0.93 samples/s) is
printed beside the measured rate. First actions (from flat) and later ones (from folded states)
are timed separately, as physics seconds per action inside the workers.
"""

from __future__ import annotations

import glob
import os
import tempfile
import time

from ffan_jax.data.generate import DataConfig, generate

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


def bench_data(episodes: int = 8, workers: int | None = None, seed: int = 1234) -> dict:
    workers = workers or os.cpu_count() or 1
    cfg = DataConfig(
        seed=seed,
        episodes={"train": episodes, "val": 0, "test": 0},
        episodes_per_shard=max(1, episodes // (2 * workers)),
    )
    par = _run(cfg, workers)
    ref = _run(cfg, 1)
    rate = par["samples"] / par["wall"]
    ref_rate = ref["samples"] / ref["wall"]
    bytes_per_sample = par["bytes"] / par["samples"]
    return {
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
    }
