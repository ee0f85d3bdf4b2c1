"""The cache paths of fold datasets and training runs under FFAN_HOME (`ffan_jax.cache`):

    FFAN_HOME/datasets/folds-HASH/   a fold dataset; HASH = `dataset_key` (the DataConfig and
                                     every simulator setting)
    FFAN_HOME/runs/NAME-HASH/        a training run; HASH = config_hash(the experiment config,
                                     its cached dataset's key included)

An experiment selects the cache with `data.dir = "cache"` (its dataset) and gets its run
directory from `ffan train` when `--run-dir` is not given.
"""

from __future__ import annotations

import dataclasses
import os

from ffan_jax.cache import CACHE, config_hash, ffan_home
from ffan_jax.data.actions import ActionConfig
from ffan_jax.data.generate import DataConfig, simulator_record
from ffan_jax.errors import InputError, MissingFileError

__all__ = [
    "data_config",
    "dataset_dir",
    "dataset_key",
    "experiment_dataset",
    "locate_data_dir",
    "resolve_data_dir",
    "run_dir",
]


# Keys of an experiment's `data` section that are not the generator's: where the data is, and
# which part of it a stage reads.
_NOT_GENERATOR = ("dir", "train_shards", "max_episode_step", "goals_dir")


def data_config(data: dict):
    """The DataConfig an experiment's `data` section asks for (seed, grid, episodes,
    episodes_per_shard, depth_size, action; the rest of the generator's defaults). A key that
    is neither the generator's nor a stage's is refused: it would otherwise be ignored, and two
    different datasets would share one cache directory."""
    fields = {f.name for f in dataclasses.fields(DataConfig)}
    unknown = sorted(set(data) - fields - set(_NOT_GENERATOR))
    if unknown:
        raise InputError(
            f"unknown data config keys {unknown}; the generator's are {sorted(fields)}"
        )
    kw = {k: data[k] for k in fields if k in data}
    if "action" in kw:
        afields = {f.name for f in dataclasses.fields(ActionConfig)}
        bad = sorted(set(kw["action"]) - afields)
        if bad:
            raise InputError(f"unknown data.action keys {bad}; choose from {sorted(afields)}")
        kw["action"] = ActionConfig(**kw["action"])
    return DataConfig(**kw)


def dataset_key(data: dict) -> str:
    """The cache key of an experiment's `data` section: the hash of its DataConfig together
    with every setting of the simulator that makes it (`ffan_jax.sim.simulator_record`: the
    resolved ClothConfig, defaults included, the MuJoCo version and SIM_REVISION). So a change
    of a simulator default, of MuJoCo or of the physics code gets a new directory, as a change
    of the config does, and the old data stays where it was."""
    dcfg = data_config(data)
    return config_hash({"data": dcfg.to_json(), "simulator": simulator_record(dcfg)})


def dataset_dir(data: dict) -> str:
    """FFAN_HOME/datasets/folds-HASH for an experiment's `data` section (`dataset_key`)."""
    return os.path.join(ffan_home(), "datasets", f"folds-{dataset_key(data)}")


def resolve_data_dir(cfg: dict) -> dict:
    """The config with data.dir "cache" replaced by its cache directory (a copy); other
    values are kept as given."""
    if cfg.get("data", {}).get("dir") != CACHE:
        return cfg
    out = dict(cfg)
    out["data"] = dict(cfg["data"], dir=dataset_dir(cfg["data"]))
    return out


def locate_data_dir(path: str) -> str:
    """A trained stage's recorded dataset directory, found again on this machine: a stage
    records its cache dataset by absolute path (FFAN_HOME/datasets/folds-HASH), so a bundle made
    elsewhere, or under another FFAN_HOME, names a path that is not here. Such a path is mapped
    to this FFAN_HOME's folds-HASH (the hash is the dataset's config, so it is the same data
    wherever it was made). Any other path is returned as given."""
    if os.path.isdir(path):
        return path
    name = os.path.basename(os.path.normpath(path))
    if name.startswith("folds-") and len(name) == len("folds-") + 12:
        here = os.path.join(ffan_home(), "datasets", name)
        if os.path.isdir(here):
            return here
        raise MissingFileError(
            f"the cached dataset {name} is neither at {path} nor in {here}; make it with "
            "`ffan data generate --config NAME` for the experiment that trained this stage "
            "(deterministic)"
        )
    return path


def run_dir(cfg: dict) -> str:
    """FFAN_HOME/runs/NAME-HASH for an experiment config. With `data.dir` "cache" the hash
    covers the dataset's key too, so a run on data of another simulator gets its own
    directory."""
    body = {k: v for k, v in cfg.items() if k != "config_path"}
    if body.get("data", {}).get("dir") == CACHE:
        body["data"] = dict(body["data"], dir=f"{CACHE}:folds-{dataset_key(body['data'])}")
    return os.path.join(ffan_home(), "runs", f"{cfg['name']}-{config_hash(body)}")


def experiment_dataset(cfg: dict) -> tuple[DataConfig, str]:
    """(DataConfig, directory) of an experiment config's dataset (in the cache when its
    data.dir is "cache")."""
    cfg = resolve_data_dir(cfg)
    return data_config(cfg["data"]), cfg["data"]["dir"]
