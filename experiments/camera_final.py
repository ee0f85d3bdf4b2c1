"""The camera policy's second pass on its own FlowNet (issue 17, docs/camera.md, "The second
pass on the refined FlowNet"): `experiments/camera_long.py` plus a `camera_final_flownet`
stage, the local refinement of `experiments/camera_refine.py` as a stage of its own: the
bundle's 9,000-step `camera_flownet` with `refine_neighbours` 16, its parameters carried over
and the refinement starting at zero (`init_partial`), trained 2,000 steps on the camera
experiment's procedural folds. The camera policy loads CKPT/camera_final_flownet, when a
bundle has it, for the flow to the aligned goal that the picks and places come from; the
alignment (shape rounds, turned fits, identity check) still reads `camera_flownet`, so a goal
the refined FlowNet would explain better turned is not turned for it.

    ffan train --config camera_final --stage camera_final_flownet \\
        --reuse camera_flownet=checkpoints/ffan/camera_flownet --resume --host-devices 2
    mkdir -p /tmp/ffan-final && cp -r checkpoints/ffan/* /tmp/ffan-final/
    ffan bundle runs/camera_final --out /tmp/ffan-final --stages camera_final_flownet
    ffan eval --set aligned,hard --method ffan --input camera --ckpt /tmp/ffan-final

About 26 min on this 2-core CPU, resumable from its checkpoints (every 500 steps).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera_long", "camera_final")
    cam = cfg["camera_flownet"]
    cfg["camera_final_flownet"] = {
        **cam,
        "init": "camera_flownet",
        "init_partial": True,
        "model": {**cam["model"], "refine_neighbours": 16},
        "steps": 2000,
    }
    return cfg
