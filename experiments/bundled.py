"""The bundled checkpoint's experiment (`checkpoints/ffan`): the default models and data, with
training shortened to fit one 2-core working session (measured: 36 min of FlowNet and 10 min of
PickNet). It trains on whatever shards of the default dataset exist when it starts; the data
event at the top of each stage's metrics.jsonl records how many samples that was."""

import os

from ffan_jax.train.config import load_config


def _default_config() -> dict:
    cfg = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "default.py"))
    cfg.pop("config_path")  # the loader records this file's own path instead
    return cfg


def get_config() -> dict:
    cfg = _default_config()
    cfg["name"] = "bundled"
    cfg["flownet"].update(steps=18000, eval_every=1000, ckpt_every=500)
    cfg["picknet"].update(steps=4000, eval_every=1000, ckpt_every=500)
    return cfg
