"""A small real experiment of the simulator-only regime (experiments/sim_only.py, the default
before procedural pretraining): its models on a 240-episode dataset (about 1k samples), sized
to generate and train in under an hour on the 2-core machine."""

import os

from ffan_jax.config import load_config


def _default_config() -> dict:
    cfg = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "sim_only.py"))
    cfg.pop("config_path")  # the loader records this file's own path instead
    return cfg


def get_config() -> dict:
    cfg = _default_config()
    cfg["name"] = "small"
    cfg["data"].update(dir="datasets/folds-small", episodes={"train": 240, "val": 24, "test": 0})
    cfg["flownet"].update(steps=3000, eval_every=250, ckpt_every=500)
    cfg["picknet"].update(steps=2000, eval_every=250, ckpt_every=500)
    return cfg
