"""`make train`'s experiment (default.py) with PickNet trained on mapped scenes: each training
sample's observation, goal and flow mapped in-plane about the observation's centroid by one of
the mesh's four symmetries that keep its diagonal edges (the identity, the half turn and the
reflections across x = y and x = -y; `ffan_jax.policy.FLOW_AVERAGES["mesh"]`), drawn per
sample (`picknet.scene_maps`; `ffan_jax.train.trainer.map_scenes`). These are the maps over
which the bundle's policy runs PickNet and keeps the surest pair (`pick_average="mesh"`,
`pick_combine="best"`). Everything else the same as the default: the same 5,000 steps, seed,
cached dataset and FlowNets. One arm of the PickNet A/B in docs/models.md ("Mapped scenes"),
against the bundle's own PickNet:

    ffan train --config picknet_maps --resume --host-devices 2 --run-dir RUN \\
        --reuse flownet=checkpoints/ffan/flownet \\
        --reuse align_flownet=checkpoints/ffan/align_flownet
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "default", "picknet_maps")
    cfg["picknet"]["scene_maps"] = "mesh"
    return cfg
