"""The camera FlowNet with a local refinement (issue 17, docs/camera.md, "Local refinement"):
`experiments/camera_long.py`'s 64 px `camera_flownet` (9,000 steps) with `refine_neighbours`
16 (`ffan_jax.models.refine`), a correction to each point's flow read from the 16 goal points
nearest its predicted destination, trained 2,000 steps on the camera experiment's procedural
folds. The FlowNet's parameters are carried over and the refinement starts at zero
(`init_partial`), so the run starts from camera_long's error. As `experiments/camera_more.py`,
it is trained as this experiment's `camera_align_flownet` stage (no turned goals), so that
camera_long's `camera_flownet` (the bundle's, or `runs/camera_long/camera_flownet`) is reused
as it is, and measured in a copy of the bundle with it in place of `camera_flownet`:

    ffan train --config camera_refine --stage camera_align_flownet \\
        --reuse camera_flownet=checkpoints/ffan/camera_flownet --resume --host-devices 2
    python experiments/tools/swap_stage.py runs/camera_refine/camera_align_flownet \\
        --into checkpoints/ffan --as camera_flownet --out /tmp/ffan-refine
    python experiments/tools/camera_goal_flow_error.py /tmp/ffan-refine --stages camera_flownet
    ffan eval --set aligned,hard --method ffan --input camera --ckpt /tmp/ffan-refine

The control, the same 2,000 steps without the refinement: the same command with `--set
camera_align_flownet.model.refine_neighbours=0 --run-dir
~/.cache/ffan_jax/runs/camera_refine_control`. Measured in docs/camera.md ("Local
refinement"); not bundled.
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "camera_long", "camera_refine")
    cam = cfg["camera_flownet"]
    cfg["camera_align_flownet"] = {
        **cam,
        "init": "camera_flownet",
        "init_partial": True,
        "model": {**cam["model"], "refine_neighbours": 16},
        "steps": 2000,
    }
    return cfg
