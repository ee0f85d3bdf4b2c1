"""`experiments/wide_folds.py` with PickNet trained on turned scenes: each training sample's
observation, goal and flow turned in-plane about the observation's centroid by a uniform
angle in +-180 deg (`picknet.scene_turn_deg`; `ffan_jax.train.trainer.turn_scenes`), a
symmetry of the task that the 800 stored samples do not show. Everything else the same; one
arm of the PickNet A/B in docs/models.md ("PickNet"), trained beside wide_folds's FlowNets,
whose own PickNet is the control:

    ffan train --config picknet_turns --resume --host-devices 2 --run-dir RUN \\
        --reuse flownet=runs/wide_folds/flownet \\
        --reuse align_flownet=runs/wide_folds/align_flownet
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "wide_folds", "picknet_turns")
    cfg["picknet"]["scene_turn_deg"] = 180.0
    return cfg
