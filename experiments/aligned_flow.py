"""Ablation for the paper comparison: the simulator-only FFAN recipe (sim_only.py) with its FlowNet trained on aligned
goals only (FFN's setting: the goal translated by up to 2 cm, never rotated), on the same 79
shards as the simulator-only checkpoint, with half its FlowNet steps and PickNet on this FlowNet's flow.

It asks how much of FFAN's gap to FFN on the aligned set comes from training one FlowNet for
rotated goals as well (`make ablation-aligned-flow`; results in README.md, Results).
"""

import os

from ffan_jax.config import load_config


def get_config() -> dict:
    cfg = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "sim_only.py"))
    cfg.pop("config_path")
    cfg["name"] = "aligned_flow"
    cfg["data"]["train_shards"] = 79
    cfg["flownet"]["augment"]["aligned_fraction"] = 1.0
    cfg["flownet"].update(steps=9000)
    cfg["picknet"].update(steps=2000)
    return cfg
