"""The full edge-feature run of 2026-12-17 (docs/models.md, "Relative-position edge features"):
`make train`'s experiment until 2026-12-21 (narrow_folds.py) at the step counts it had then,
24,000 FlowNet and 8,000 PickNet steps, with relative-position edge features in both FlowNets
(which default.py now has). It shares default.py's cached dataset (the same data config, so the
same hash):

    ffan train --config edge_features --resume --host-devices 2
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "narrow_folds", "edge_features")
    for stage in ("flownet", "align_flownet"):
        cfg[stage]["model"]["edge_features"] = True
    cfg["flownet"]["steps"] = 24000
    cfg["picknet"]["steps"] = 8000
    return cfg
