"""The camera FlowNet fine-tuned on goals seen by a turned camera (issue 17, docs/camera.md,
"Goals off the observation's lattice"): the bundle's 9,000-step `camera_flownet` trained 2,000
steps more with `camera.goal_turn` (each goal cloud on a pixel lattice turned by a random
angle, as a goal that the policy's fit turned onto the observation is), carried by the
`camera_final_flownet` stage with `camera_flownet`'s model (no refinement), bundled as the
alignment's FlowNet (`ffan bundle --stages RUN_STAGE=BUNDLE_STAGE`):

    ffan train --config camera_turn --stage camera_final_flownet \\
        --reuse camera_flownet=checkpoints/ffan/camera_flownet --resume --host-devices 2
    mkdir -p /tmp/ffan-camera-turn && cp -r checkpoints/ffan/* /tmp/ffan-camera-turn/
    ffan bundle runs/camera_turn --out /tmp/ffan-camera-turn \\
        --stages camera_final_flownet=camera_flownet

About 20 min on this 2-core CPU, resumable from its checkpoints (every 500 steps).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera_final", "camera_turn")
    cam = cfg["camera_flownet"]
    cfg["camera_final_flownet"] = {
        **cam,
        "init": "camera_flownet",
        "camera": {**cam["camera"], "goal_turn": True},
        "steps": 2000,
    }
    return cfg
