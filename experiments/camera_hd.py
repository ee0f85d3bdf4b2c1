"""FFAN on camera clouds from a 128 px top camera (issue 17, docs/camera.md, "A sharper
camera"): the camera experiment with its `camera_flownet` trained on clouds sampled as that
camera sees them, one point per 4.2 mm pixel of the visible cloth, 1,000 of them kept by
farthest-point sampling (what the camera path does, `ffan_jax.sim.observe`). A pick is an
observed point, so the sharper camera's picks lie nearer the cloth's corners and edges.

    ffan train --config camera_hd --stage camera_flownet --reuse flownet=checkpoints/ffan/flownet \\
        --host-devices 2
    cp -r checkpoints/ffan /tmp/ffan-hd
    ffan bundle runs/camera_hd --out /tmp/ffan-hd --stages camera_flownet
    ffan eval --set aligned --method ffan --input camera --ckpt /tmp/ffan-hd --first-pass flow

The camera policy takes the observation camera's resolution from its FlowNet's pixel
(`ffan_jax.sim.observe.cloud_for_pixel`: 64 px x 8.4 mm / pixel). Measured in docs/camera.md
("A sharper camera"); not bundled.
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera", "camera_hd")
    cam = cfg["camera_flownet"]
    cam["camera"] = {**cam["camera"], "pixel": 0.0042, "keep": "fps"}
    cam["steps"] = 2000
    cam["eval_every"] = 500
    # Trained from the camera experiment's camera_align_flownet, not here.
    del cfg["camera_align_flownet"], cfg["camera_picknet"]
    return cfg
