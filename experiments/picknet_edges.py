"""`make train`'s experiment (default.py) with relative-position edge features in PickNet's GAT
encoder, as in the FlowNets (models/picknet.py). Everything else the same; one arm of the
PickNet A/B in docs/models.md ("PickNet"), trained beside the default's FlowNets:

    ffan train --config picknet_edges --resume --host-devices 1 --run-dir RUN \\
        --reuse flownet=checkpoints/ffan/flownet \\
        --reuse align_flownet=checkpoints/ffan/align_flownet
"""

from ffan_jax.train.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "default", "picknet_edges")
    cfg["picknet"]["model"]["edge_features"] = True
    return cfg
