"""The camera experiment with its `camera_flownet` trained three times as long (issue 17,
docs/camera.md, "The camera FlowNet trained longer"): 9,000 steps from the bundle's mesh
FlowNet instead of 3,000, the rest as `experiments/camera.py`. The bundle's camera FlowNet
under-folds at the cloud's outline, and 2,000 more steps (`experiments/camera_more.py`) moved
every figure a little the right way; this is the camera FlowNet trained longer as a stage of
its own, so that it can be bundled with the config that trained it:

    ffan train --config camera_long --stage camera_flownet \\
        --reuse flownet=checkpoints/ffan/flownet --resume --host-devices 2
    ffan train --config camera_long --stage camera_align_flownet --resume --host-devices 2
    mkdir -p /tmp/ffan-long && cp -r checkpoints/ffan/* /tmp/ffan-long/
    ffan bundle runs/camera_long --out /tmp/ffan-long --stages camera_flownet,camera_align_flownet
    ffan eval --set aligned,hard --method ffan --input camera --ckpt /tmp/ffan-long

About 80 min on this 2-core CPU for the first stage, resumable from its checkpoints (every 500
steps). Bundled in checkpoints/ffan since 2026-12-25 (`make train-camera` runs these steps into
checkpoints/ffan itself); measured in docs/camera.md ("The camera FlowNet trained longer").
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera", "camera_long")
    cam = cfg["camera_flownet"]
    cam["steps"] = 9000
    cam["eval_every"] = 1000
    del cfg["camera_picknet"]
    return cfg
