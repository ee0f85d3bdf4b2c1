"""Experiment configs: the one way a run, a dataset or the paper's experiments are configured.

An experiment is `experiments/NAME.py` with `get_config()` returning a nested dict of sections:
`data` (the dataset), one section per training stage (`flownet`, `picknet`, ...), and the
`seed` and `name`. `load_config("NAME")` finds it beside the package (in the checkout that
`make setup` installs), not relative to the working directory; a path to a `.py` file works too.

Each section is turned into a kernel's frozen dataclass by one constructor that refuses unknown
keys: `ffan_jax.data.cache.data_config` (DataConfig), `ffan_jax.data.procedural.procedural_config`
(ProceduralConfig), `ffan_jax.models.create_model` (a model's section), so a config is checked
where it is used and a dataclass's defaults are the only defaults.

`apply_overrides(cfg, ["flownet.lr=3e-4", ...])` sets existing fields only, typed and checked by
ml_collections' locked `ConfigDict` (the convention of Flax's examples): an unknown field or a
value of another type (`flownet.lr=abc`) is an error, never a silently different run.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os

import ml_collections

from ffan_jax.errors import InputError, MissingFileError

__all__ = ["EXPERIMENTS_DIR", "apply_overrides", "derive_config", "load_config"]

# experiments/ of the checkout this package is installed from (`pip install -e .`).
EXPERIMENTS_DIR = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments"
)


def config_path(path_or_name: str) -> str:
    """experiments/NAME.py beside the package for a bare NAME; a path to a .py file as given."""
    if path_or_name.endswith(".py") or os.sep in path_or_name:
        return path_or_name
    return os.path.join(EXPERIMENTS_DIR, f"{path_or_name}.py")


def load_config(path_or_name: str) -> dict:
    """Load an experiment (a NAME in experiments/, or a path to such a file) and return its
    config dict, with `config_path` recording the file."""
    path = config_path(path_or_name)
    if not os.path.exists(path):
        names = sorted(f[:-3] for f in os.listdir(EXPERIMENTS_DIR) if f.endswith(".py"))
        raise MissingFileError(f"config {path} not found; the experiments are {names}")
    spec = importlib.util.spec_from_file_location("ffan_experiment_config", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    if not hasattr(mod, "get_config"):
        raise InputError(f"config {path} has no get_config()")
    cfg = mod.get_config()
    cfg.setdefault("config_path", path)
    return cfg


def derive_config(here: str, base: str, name: str) -> dict:
    """`base`'s config (the file `base`.py beside the file `here`) renamed `name`, for an
    experiment that changes a few of its fields; the loader records the deriving file's own
    path."""
    cfg = load_config(os.path.join(os.path.dirname(os.path.abspath(here)), f"{base}.py"))
    cfg.pop("config_path")
    cfg["name"] = name
    return cfg


def _parse(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def apply_overrides(cfg: dict, overrides: list[str]) -> dict:
    """A copy of `cfg` with each "a.b.c=VALUE" set (VALUE parsed as JSON, else a string).

    The field must exist, and the value must have its type (an int is taken for a float field;
    a field that is None takes any value): checked by a locked ml_collections ConfigDict. Only
    the overridden fields change; the rest of the config is left exactly as it was.
    """
    out = copy.deepcopy(cfg)
    if not overrides:
        return out
    checked = ml_collections.ConfigDict(cfg)
    checked.lock()
    for item in overrides:
        if "=" not in item:
            raise InputError(f"--set expects key=value, got {item!r}")
        key, value = item.split("=", 1)
        parts = key.split(".")
        node, target = checked, out
        for p in parts[:-1]:
            if not isinstance(target.get(p) if isinstance(target, dict) else None, dict):
                raise InputError(f"unknown config field {key!r}")
            node, target = node[p], target[p]
        if parts[-1] not in target:
            raise InputError(f"unknown config field {key!r}")
        try:
            node[parts[-1]] = _parse(value)
        except (TypeError, KeyError, AttributeError) as e:
            raise InputError(
                f"--set {item}: {key} is {type(target[parts[-1]]).__name__} "
                f"({target[parts[-1]]!r}); {value!r} is not ({type(e).__name__})"
            ) from None
        new = node[parts[-1]]
        target[parts[-1]] = new.to_dict() if isinstance(new, ml_collections.ConfigDict) else new
    return out
