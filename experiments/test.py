"""CPU-sized config used by the tests: a 10 x 10 cloth, narrow nets, a few steps."""


def get_config() -> dict:
    return {
        "name": "test",
        "seed": 0,
        "data": {"dir": "datasets/test-folds", "grid": 10,
                 "episodes": {"train": 6, "val": 2, "test": 0}},
        "flownet": {
            "model": {"width": 16, "heads": 2, "query_block": 0},
            "batch_size": 4,
            "lr": 3e-3,
            "warmup_steps": 5,
            "steps": 30,
            "pick_weight": 10.0,
            "augment": {"rotate": True, "max_angle_deg": 180.0, "max_translation": 0.02},
            "eval_every": 10,
            "ckpt_every": 10,
            "log_every": 5,
        },
        "picknet": {
            "model": {"width": 16, "heads": 2},
            "batch_size": 4,
            "lr": 3e-3,
            "warmup_steps": 5,
            "steps": 20,
            "flow_input": "predicted",
            "label_sigma": 0.02,
            "gaussian_sigma": 0.03,
            "pick_weight": 10.0,
            "eval_every": 10,
            "ckpt_every": 10,
            "log_every": 5,
        },
    }
