"""`make train`'s experiment until 2026-12-21 (narrow_folds.py) with the paper's plain GAT
encoder: no relative-position edge features in either FlowNet, everything else the same (the
control of docs/models.md, "The default run"). It shares default.py's cached dataset:

    ffan train --config plain_gat --resume --host-devices 2
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "narrow_folds", "plain_gat")
    for stage in ("flownet", "align_flownet"):
        cfg[stage]["model"]["edge_features"] = False
    return cfg
