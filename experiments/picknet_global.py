"""`make train`'s experiment (default.py) with PickNet's `global_context` on: its head also sees
the cloud's feature maximum over the nodes (models/picknet.py). Everything else the same; one
arm of the PickNet A/B in docs/models.md ("PickNet"), trained beside the default's FlowNets:

    ffan train --config picknet_global --resume --host-devices 1 --run-dir RUN \\
        --reuse flownet=checkpoints/ffan/flownet \\
        --reuse align_flownet=checkpoints/ffan/align_flownet
"""

from ffan_jax.train.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "default", "picknet_global")
    cfg["picknet"]["model"]["global_context"] = True
    return cfg
