"""A small real experiment: the default models on a 240-episode dataset (about 1k samples),
sized to generate and train in under an hour on the 2-core machine."""

import importlib.util
import os


def _default_config() -> dict:
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "default.py")
    spec = importlib.util.spec_from_file_location("ffan_experiment_default", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()


def get_config() -> dict:
    cfg = _default_config()
    cfg["name"] = "small"
    cfg["data"].update(dir="datasets/folds-small",
                       episodes={"train": 240, "val": 24, "test": 0})
    cfg["flownet"].update(steps=3000, eval_every=250, ckpt_every=500)
    cfg["picknet"].update(steps=2000, eval_every=250, ckpt_every=500)
    return cfg
