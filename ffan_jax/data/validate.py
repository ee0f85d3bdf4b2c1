"""Dataset validation: every shard readable, shapes right, values finite, flow = goal - obs,
pick indices consistent with the arms, and no sample twice. Bad shards are reported by name."""

from __future__ import annotations

import glob
import hashlib
import json
import os

import numpy as np

from ffan_jax.data.generate import SAMPLE_KEYS, DataConfig
from ffan_jax.data.shards import ShardError, read_shard
from ffan_jax.errors import InputError, MissingFileError

__all__ = ["check_dataset", "validate_dataset"]


def _check_shard(arrays: dict, n: int) -> list[str]:
    problems = []
    s = len(arrays["obs"])
    expect = {
        "obs": (s, n, 3),
        "goal": (s, n, 3),
        "flow": (s, n, 3),
        "pick_vertex": (s, 2),
        "pick": (s, 2, 3),
        "place": (s, 2, 3),
        "arms": (s, 2),
        "episode": (s,),
        "step": (s,),
    }
    for k, shape in expect.items():
        if arrays[k].shape != shape:
            problems.append(f"{k} has shape {arrays[k].shape}, expected {shape}")
    if problems:
        return problems
    for k in ("obs", "goal", "flow"):
        if not np.all(np.isfinite(arrays[k])):
            problems.append(f"{k} has non-finite values")
    if not np.array_equal(arrays["flow"], arrays["goal"] - arrays["obs"]):
        err = np.abs(arrays["flow"] - (arrays["goal"] - arrays["obs"])).max()
        problems.append(f"flow != goal - obs (max error {err:.3g} m)")
    pv, arms = arrays["pick_vertex"], arrays["arms"]
    if np.any(pv >= n) or np.any((pv < 0) & arms) or np.any((pv >= 0) & ~arms):
        problems.append("pick_vertex out of range or inconsistent with arms")
    if not np.all(arms[:, 0]):
        problems.append("arm 1 inactive in some sample")
    active = arms[:, :, None].repeat(3, axis=2)
    if not np.all(np.isfinite(arrays["pick"][active])) or not np.all(
        np.isfinite(arrays["place"][active])
    ):
        problems.append("non-finite pick or place for an active arm")
    return problems


def validate_dataset(data_dir: str) -> dict:
    """Check every shard under data_dir. Returns {"ok", "shards", "samples", "bad": {name: why}}."""
    cfg_path = os.path.join(data_dir, "config.json")
    if not os.path.exists(cfg_path):
        raise MissingFileError(f"no dataset at {data_dir} (missing config.json)")
    with open(cfg_path) as f:
        cfg = DataConfig.from_json(json.load(f))
    n = cfg.grid * cfg.grid
    paths = sorted(glob.glob(os.path.join(data_dir, "*-*.npz")))
    bad: dict[str, str] = {}
    seen: dict[str, str] = {}
    samples = 0
    for p in paths:
        name = os.path.basename(p)
        try:
            arrays, meta = read_shard(p, keys=SAMPLE_KEYS)
        except (ShardError, FileNotFoundError) as e:
            bad[name] = str(e)
            continue
        problems = _check_shard(arrays, n)
        if meta.get("config") != cfg.to_json():
            problems.append("shard config differs from the dataset's config.json")
        for i in range(len(arrays["obs"])):
            h = hashlib.sha1(arrays["obs"][i].tobytes() + arrays["goal"][i].tobytes()).hexdigest()
            if h in seen:
                problems.append(f"sample {i} duplicates one in {seen[h]}")
                break
            seen[h] = name
        if problems:
            bad[name] = "; ".join(problems)
        samples += len(arrays["obs"])
    expected = sum(cfg.num_shards(s) for s in cfg.episodes)
    missing = expected - len(paths)
    return {
        "ok": not bad and missing == 0,
        "shards": len(paths),
        "expected_shards": expected,
        "samples": samples,
        "bad": bad,
    }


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
