"""The 128 px camera FlowNet of `experiments/camera_hd.py` with its loss weighted towards the
points that move most (issue 17, docs/camera.md, "Where the flow matters"): each observed
point's end-point error counts 1 + 4 x its flow over the sample's largest
(`ffan_jax.train.camera.flow_weights`), so a fold's pick, whose flow is the policy's place,
counts five times a still point. Otherwise as camera_hd (same init, steps and samples), so
the two are an A/B of the weight alone. `camera_align_flownet`, the rotation search's FlowNet,
goes on from it as in the camera experiment (1,000 steps on goals turned by up to 10 deg and
moved by up to 5 cm), with the same camera and weight.

    ffan train --config camera_weighted --stage camera_flownet \\
        --reuse flownet=checkpoints/ffan/flownet --host-devices 2
    ffan train --config camera_weighted --stage camera_align_flownet --host-devices 2
    cp -r checkpoints/ffan /tmp/ffan-weighted
    ffan bundle runs/camera_weighted --out /tmp/ffan-weighted \\
        --stages camera_flownet,camera_align_flownet
    python experiments/tools/camera_goal_flow_error.py /tmp/ffan-weighted --stages camera_flownet
    ffan eval --set aligned --method ffan --input camera --ckpt /tmp/ffan-weighted --first-pass flow
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera_hd", "camera_weighted")
    cfg["camera_flownet"]["flow_weight"] = 4.0
    cfg["camera_align_flownet"] = {
        **cfg["camera_flownet"],
        "init": "camera_flownet",
        "steps": 1000,
        "augment": dict(cfg["align_flownet"]["augment"]),
    }
    return cfg
