"""The camera experiment with an alignment FlowNet for a fast first pass (issue 17,
docs/camera.md, "A fast first pass"): `camera_align_flownet` fine-tuned from the camera
experiment's `camera_flownet` for 2,000 steps on goals turned by up to 10 deg and moved by up to
5 cm, each cloud thinned to a random count between 128 points and all of its points
(`camera.min_points`), so the camera policy's first pass can run on a subsample of each cloud
(`--search-points`).

    ffan train --config camera_fast --stage camera_align_flownet \\
        --reuse camera_flownet=checkpoints/ffan/camera_flownet --host-devices 2
    cp -r checkpoints/ffan /tmp/ffan-fast
    ffan bundle runs/camera_fast --out /tmp/ffan-fast --stages camera_align_flownet

The bundle's own `camera_align_flownet` is the camera experiment's (1,000 steps, full clouds).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera", "camera_fast")
    align = cfg["camera_align_flownet"]
    align["steps"] = 2000
    align["camera"] = {**align["camera"], "min_points": 128}
    del cfg["camera_picknet"]
    return cfg
