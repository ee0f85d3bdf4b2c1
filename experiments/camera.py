"""FFAN on camera clouds (issue 17, docs/camera.md): the default experiment plus the
`camera_flownet` stage, FFAN's FlowNet fine-tuned from the trained mesh `flownet` on procedural
folds seen by the top camera (`ffan_jax.data.camera.pixel_samples`: one point per 8.4 mm pixel of
the visible cloth, at most 1,000 per cloud, each cloud on its own 8-neighbour graph), aligned
goals (the camera policy's second pass).

    ffan train --config camera --stage camera_flownet --reuse flownet=checkpoints/ffan/flownet \\
        --host-devices 2

trains it from the bundle's FlowNet with no simulator data (the cached dataset's validation
split, when there, is its validation, seen as camera clouds). `camera_align_flownet` goes on
from it on goals turned by up to 10 deg and moved by up to 5 cm, for the rotation search
(`make train-camera` trains both and adds them to checkpoints/ffan). The `camera_picknet`
stage, both PickNets fine-tuned from the bundle's `picknet` on the cached simulator dataset's
samples seen as camera clouds, on the camera FlowNet's flow, did not help in closed loop
(docs/camera.md) and is not bundled:

    ffan train --config camera --stage camera_picknet --reuse picknet=checkpoints/ffan/picknet \\
        --resume --host-devices 2
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "default", "camera")
    cfg["camera_flownet"] = {
        "init": "flownet",
        "model": dict(cfg["flownet"]["model"]),
        "batch_size": 8,
        "lr": 3e-4,
        "warmup_steps": 100,
        "steps": 3000,
        "camera": {"n_obs": 1000, "n_goal": 1000, "k": 8, "sampler": "pixels"},
        "procedural": dict(cfg["flownet"]["procedural"]),
        "eval_every": 500,
        "ckpt_every": 500,
        "log_every": 50,
    }
    # The rotation search's FlowNet: camera_flownet fine-tuned on goals turned by up to 10 deg
    # and moved by up to 5 cm (the default run's align_flownet, on clouds).
    cfg["camera_align_flownet"] = {
        **cfg["camera_flownet"],
        "init": "camera_flownet",
        "steps": 1000,
        "augment": dict(cfg["align_flownet"]["augment"]),
    }
    pick = cfg["picknet"]
    cfg["camera_picknet"] = {
        "init": "picknet",
        "model": dict(pick["model"]),
        "batch_size": 8,
        "lr": 1e-4,
        "warmup_steps": 100,
        "steps": 2000,
        "flow_input": "predicted",
        "label_sigma": pick["label_sigma"],
        "gaussian_sigma": pick["gaussian_sigma"],
        "pick_weight": pick["pick_weight"],
        "camera": dict(cfg["camera_flownet"]["camera"]),
        "eval_every": 500,
        "ckpt_every": 500,
        "log_every": 50,
    }
    return cfg
