"""Experiment configs: `experiments/NAME.py` defines `get_config()` returning a nested dict.

`--set a.b=value` overrides one existing field (value parsed as JSON, else kept as a string);
an unknown field is an error, so a typo never trains silently with the default.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os

__all__ = ["apply_overrides", "derive_config", "load_config"]


def load_config(path_or_name: str) -> dict:
    """Load `experiments/NAME.py` (or a path to such a file) and return its config dict."""
    path = path_or_name
    if not path.endswith(".py"):
        path = os.path.join("experiments", f"{path_or_name}.py")
    if not os.path.exists(path):
        raise FileNotFoundError(f"config {path} not found")
    spec = importlib.util.spec_from_file_location("ffan_experiment_config", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    if not hasattr(mod, "get_config"):
        raise ValueError(f"config {path} has no get_config()")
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
    cfg = copy.deepcopy(cfg)
    for item in overrides or []:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, value = item.split("=", 1)
        node = cfg
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ValueError(f"unknown config field {key!r}")
            node = node[p]
        if parts[-1] not in node:
            raise ValueError(f"unknown config field {key!r}")
        node[parts[-1]] = _parse(value)
    return cfg
