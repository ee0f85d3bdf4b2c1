"""The bundle's 64 px `camera_flownet` trained further (issue 17, docs/camera.md, "Where the
camera FlowNet falls short"): 2,000 more steps at a third of the learning rate, on the same
procedural folds seen as camera clouds. It is trained as this experiment's
`camera_align_flownet` stage (which starts from `camera_flownet`, here with no turned goals),
so that the bundle's `camera_flownet` is reused as it is:

    ffan train --config camera_more --stage camera_align_flownet \\
        --reuse camera_flownet=checkpoints/ffan/camera_flownet --resume --host-devices 2
    mkdir -p /tmp/ffan-more && cp -r checkpoints/ffan/* /tmp/ffan-more/
    rm -rf /tmp/ffan-more/camera_flownet
    cp -r runs/camera_more/camera_align_flownet /tmp/ffan-more/camera_flownet
    python experiments/tools/camera_goal_flow_error.py /tmp/ffan-more --stages camera_flownet

(the run directory's name carries the config's hash: `ffan train` prints it). Measured in
docs/camera.md; not bundled.
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera", "camera_more")
    cfg["camera_align_flownet"] = {
        **cfg["camera_flownet"],
        "init": "camera_flownet",
        "lr": 1e-4,
        "steps": 2000,
    }
    del cfg["camera_picknet"]
    return cfg
