"""The bundled checkpoint's experiment (`checkpoints/ffan`): the default models and data, with
training shortened to fit one 2-core working session (about 45 min of FlowNet and 13 min of
PickNet). It trains on whatever shards of the default dataset exist when it starts; the data
event at the top of each stage's metrics.jsonl records how many samples that was."""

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
    cfg["name"] = "bundled"
    cfg["flownet"].update(steps=18000, eval_every=1000, ckpt_every=500)
    cfg["picknet"].update(steps=4000, eval_every=1000, ckpt_every=500)
    return cfg
