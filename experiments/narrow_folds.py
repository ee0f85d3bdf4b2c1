"""`make train`'s experiment (default.py) with the procedural generator's own fold range,
10-50% of the cloth's vertices (`generator: {}`) in both FlowNet stages, instead of
default.py's 10-60%: `make train`'s experiment until the widened range was adopted
(docs/models.md, "The largest fold"). The A/B experiments recorded against it
(edge_features, plain_gat, ft_top_flow, ft_fraction, picknet_edges, picknet_global,
picknet_uniform_picks) derive from it, so their configs and cached runs are unchanged. It
shares default.py's cached dataset:

    ffan train --config narrow_folds --resume --host-devices 2
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "default", "narrow_folds")
    for stage in ("flownet", "align_flownet"):
        cfg[stage]["procedural"]["generator"] = {}
    return cfg
