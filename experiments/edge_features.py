"""`make train`'s experiment (default.py) with relative-position edge features in FlowNet's GAT
encoder (`flownet.model.edge_features`, both FlowNets), everything else the same: the full run
behind the controlled 3,000-step A/B in docs/models.md ("Relative-position edge features").
It shares default.py's cached dataset (the same data config, so the same hash):

    ffan train --config edge_features --resume --host-devices 2
"""

import os

from ffan_jax.train.config import load_config


def get_config() -> dict:
    here = os.path.dirname(os.path.abspath(__file__))
    cfg = load_config(os.path.join(here, "default.py"))
    cfg.pop("config_path")  # the loader records this file's own path instead
    cfg["name"] = "edge_features"
    for stage in ("flownet", "align_flownet"):
        cfg[stage]["model"]["edge_features"] = True
    return cfg
