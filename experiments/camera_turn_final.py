"""The second pass's FlowNet fine-tuned on goals seen by a turned camera (issue 17,
docs/camera.md, "Goals off the observation's lattice"): the bundle's `camera_final_flownet`
(the camera FlowNet with the local refinement) trained 2,000 steps more with
`camera.goal_turn`, as `experiments/camera_turn.py` trains `camera_flownet`, carried by the
`camera_align_flownet` stage with the final FlowNet's model, bundled under
that stage's name (`ffan bundle --stages RUN_STAGE=BUNDLE_STAGE`):

    ffan train --config camera_turn_final --stage camera_align_flownet \\
        --reuse camera_flownet=checkpoints/ffan/camera_flownet \\
        --reuse camera_final_flownet=checkpoints/ffan/camera_final_flownet --resume --host-devices 2
    mkdir -p /tmp/ffan-camera-turn-final && cp -r checkpoints/ffan/* /tmp/ffan-camera-turn-final/
    ffan bundle runs/camera_turn_final --out /tmp/ffan-camera-turn-final \\
        --stages camera_align_flownet=camera_final_flownet

About 20 min on this 2-core CPU, resumable from its checkpoints (every 500 steps).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera_final", "camera_turn_final")
    fin = cfg["camera_final_flownet"]
    cfg["camera_align_flownet"] = {
        **fin,
        "init": "camera_final_flownet",
        "init_partial": False,
        "camera": {**fin["camera"], "goal_turn": True},
        "steps": 2000,
    }
    return cfg
