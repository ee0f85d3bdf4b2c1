"""`ffan data`: make (resumably) or validate a fold dataset, with a progress bar.

`experiment_dataset(config)` is the dataset an experiment config names (its `data` section; in
the cache when `data.dir` is "cache"); `generate_dataset` makes or resumes it; `check_dataset`
raises when a dataset fails validation.
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

from ffan_jax.data import cache as data_cache
from ffan_jax.data.generate import DataConfig, generate
from ffan_jax.data.validate import validate_dataset
from ffan_jax.errors import InputError

__all__ = ["check_dataset", "experiment_dataset", "generate_dataset"]


def experiment_dataset(cfg: dict) -> tuple[DataConfig, str]:
    """(DataConfig, directory) of an experiment config's dataset."""
    cfg = data_cache.resolve_data_dir(cfg)
    return data_cache.data_config(cfg["data"]), cfg["data"]["dir"]


def generate_dataset(
    cfg: DataConfig,
    out_dir: str,
    *,
    splits=("train", "val", "test"),
    shard_index: int = 0,
    num_shards: int = 1,
    workers: int | None = None,
) -> dict:
    """`generate` with a progress bar of shards and samples/s; totals with "seconds"."""
    t0 = time.perf_counter()
    with tqdm(desc="data generate", unit="shard", file=sys.stderr) as bar:
        count = {"samples": 0}

        def tick(res):
            count["samples"] += res["samples"]
            rate = count["samples"] / (time.perf_counter() - t0)
            bar.set_postfix(samples=count["samples"], samples_per_s=f"{rate:.2f}")
            bar.update(1)

        def plan(todo, done):
            bar.reset(total=todo)
            bar.set_description(f"data generate ({done} shards already done)")

        totals = generate(
            cfg,
            out_dir,
            splits=tuple(splits),
            shard_index=shard_index,
            num_shards=num_shards,
            workers=workers,
            progress=tick,
            plan=plan,
        )
    totals["seconds"] = time.perf_counter() - t0
    return totals


def check_dataset(out_dir: str) -> dict:
    """`validate_dataset`'s report; InputError when the dataset fails validation."""
    report = validate_dataset(out_dir)
    if not report["ok"]:
        names = ", ".join(report["bad"]) or "none"
        raise InputError(
            f"dataset {out_dir} failed validation: bad shards: {names}; "
            f"{report['shards']}/{report['expected_shards']} shards present"
        )
    return report
