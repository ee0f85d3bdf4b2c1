"""The camera experiment with an alignment FlowNet for a fast first pass (issue 17,
docs/camera.md, "A fast first pass"): `camera_align_flownet` fine-tuned from
`experiments/camera_long.py`'s `camera_flownet` (the bundle's) for 2,000 steps on goals turned by
up to 10 deg and moved by up to 5 cm, each cloud thinned to a random count between 128 points
and all of its points (`camera.min_points`), so the camera policy's first pass can run on a
subsample of each cloud (`--search-points`).

    ffan train --config camera_fast --stage camera_align_flownet \\
        --reuse camera_flownet=checkpoints/ffan/camera_flownet --resume --host-devices 2
    cp -r checkpoints/ffan /tmp/ffan-fast
    ffan bundle runs/camera_fast --out /tmp/ffan-fast --stages camera_align_flownet
    ffan eval --set aligned,hard --method ffan --input camera --ckpt /tmp/ffan-fast \\
        --search-points 128 --search-place centroid --shape-grid 128

The bundle's own `camera_align_flownet` is camera_long's (1,000 steps, full clouds). Until
2026-12-25 this experiment went on from the 3,000-step `camera_flownet` of
`experiments/camera.py`.
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera_long", "camera_fast")
    align = cfg["camera_align_flownet"]
    align["steps"] = 2000
    align["camera"] = {**align["camera"], "min_points": 128}
    return cfg
