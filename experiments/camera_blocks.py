"""The camera FlowNet with one more round of matching (issue 17, docs/camera.md, "A second
round of matching"): `experiments/camera_long.py`'s 64 px `camera_flownet` (9,000 steps) with
`cross_blocks` 1 (`ffan_jax.models.attention.CrossBlock`: the observation's features, already
informed by the goal, attend to the goal again, then a feed-forward layer), trained 2,000
steps on the camera experiment's procedural folds. The FlowNet's parameters are carried over
and the block starts at zero (`init_partial`), so the run starts from camera_long's error. As
`experiments/camera_refine.py`, it is trained as this experiment's `camera_align_flownet`
stage (no turned goals), so that camera_long's `camera_flownet` is reused as it is, and
measured in a copy of the bundle with it in place of `camera_flownet`:

    ffan train --config camera_blocks --stage camera_align_flownet \\
        --reuse camera_flownet=checkpoints/ffan/camera_flownet --resume --host-devices 2
    python experiments/tools/swap_stage.py runs/camera_blocks/camera_align_flownet \\
        --into checkpoints/ffan --as camera_flownet --out /tmp/ffan-blocks
    python experiments/tools/camera_goal_flow_error.py /tmp/ffan-blocks --stages camera_flownet
    ffan eval --set aligned,hard --method ffan --input camera --ckpt /tmp/ffan-blocks

Its control is camera_refine's (the same 2,000 steps with no added module).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera_long", "camera_blocks")
    cam = cfg["camera_flownet"]
    cfg["camera_align_flownet"] = {
        **cam,
        "init": "camera_flownet",
        "init_partial": True,
        "model": {**cam["model"], "cross_blocks": 1},
        "steps": 2000,
    }
    return cfg
