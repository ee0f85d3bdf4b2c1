"""Where generated data and training runs live outside the checkout, and the config hash that
keys them (`ffan_jax.data.cache` has the paths of datasets and runs).

`$FFAN_HOME` (default `~/.cache/ffan_jax`) holds:

    FFAN_HOME/datasets/folds-HASH/   a fold dataset; HASH = `dataset_key` (the DataConfig and
                                     every simulator setting)
    FFAN_HOME/runs/NAME-HASH/        a training run; HASH = config_hash(the experiment config,
                                     its cached dataset's key included)

so a deleted or re-cloned checkout loses neither, and a change of config gets a new directory
instead of silently reusing the old one. Every cached directory records its config (the
dataset's and each stage's `config.json`); opening one with another config is refused with an
error that names both hashes.

An experiment selects the cache with `data.dir = "cache"` (its dataset) and gets its run
directory from `ffan train` when `--run-dir` is not given.
"""

from __future__ import annotations

import hashlib
import json
import os

__all__ = ["CACHE", "config_hash", "differing_keys", "ffan_home"]

CACHE = "cache"  # the value of data.dir that selects FFAN_HOME/datasets/folds-HASH


def ffan_home() -> str:
    """$FFAN_HOME, or ~/.cache/ffan_jax."""
    home = os.environ.get("FFAN_HOME") or os.path.join(
        os.path.expanduser("~"), ".cache", "ffan_jax"
    )
    return os.path.abspath(home)


def config_hash(config) -> str:
    """12 hex digits of the SHA-256 of the config's canonical JSON (sorted keys)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def differing_keys(have: dict, want: dict) -> list[str]:
    """The top-level keys whose values differ between two recorded configs (or that only one
    has), sorted: what a refusal to reuse a cached directory names."""
    return sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
