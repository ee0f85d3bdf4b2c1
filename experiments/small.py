"""A small real experiment: the default models on a 240-episode dataset (about 1k samples),
sized to generate and train in under an hour on the 2-core machine."""


def get_config() -> dict:
    return {
        "name": "small",
        "seed": 0,
        "data": {
            "dir": "datasets/folds-small",
            "grid": 25,
            # Episodes per split for `make train` when the dataset is missing (3-5 samples each).
            "episodes": {"train": 240, "val": 24, "test": 0},
        },
        "flownet": {
            "model": {"width": 64, "heads": 4, "query_block": 125},
            "batch_size": 8,
            "lr": 1e-3,
            "warmup_steps": 200,
            "steps": 3000,
            "pick_weight": 10.0,
            "augment": {"rotate": True, "max_angle_deg": 180.0, "max_translation": 0.02},
            "eval_every": 250,
            "ckpt_every": 500,
            "log_every": 50,
        },
        "picknet": {
            "model": {"width": 64, "heads": 4},
            "batch_size": 8,
            "lr": 1e-4,
            "warmup_steps": 200,
            "steps": 2000,
            "flow_input": "predicted",  # FFN trains PickNet on FlowNet's predicted flow; or "gt"
            "label_sigma": 0.01,
            "gaussian_sigma": 0.02,
            "pick_weight": 10.0,
            "eval_every": 250,
            "ckpt_every": 500,
            "log_every": 50,
        },
    }
