"""The default FFAN experiment: FlowNet then PickNet on the default 25 x 25 fold dataset."""


def get_config() -> dict:
    return {
        "name": "default",
        "seed": 0,
        "data": {
            "dir": "datasets/folds",
            "grid": 25,
            # Episodes per split for `make train` when the dataset is missing (3-5 samples each).
            "episodes": {"train": 2500, "val": 125, "test": 125},
        },
        "flownet": {
            # transformer: "cross" (one cross-attention, the benchmark peer's architecture) or
            # "dcp" (DCP's Transformer: self-attention on each cloud, then cross-attention).
            "model": {"width": 64, "heads": 4, "query_block": 125, "transformer": "cross"},
            "batch_size": 8,
            "lr": 1e-3,
            "warmup_steps": 200,
            "steps": 30000,
            "pick_weight": 10.0,
            # Goals rotated uniformly in +-180 deg, except a fraction left aligned: the policy
            # re-estimates flow on aligned pairs after RANSAC, so the model must do both.
            "augment": {
                "rotate": True,
                "max_angle_deg": 180.0,
                "max_translation": 0.02,
                "aligned_fraction": 0.3,
            },
            "eval_every": 1000,
            "ckpt_every": 1000,
            "log_every": 50,
        },
        "picknet": {
            "model": {"width": 64, "heads": 4},
            "batch_size": 8,
            "lr": 1e-4,
            "warmup_steps": 200,
            "steps": 20000,
            "flow_input": "predicted",  # FFN trains PickNet on FlowNet's predicted flow; or "gt"
            "label_sigma": 0.01,
            "gaussian_sigma": 0.02,
            "pick_weight": 10.0,
            "eval_every": 1000,
            "ckpt_every": 1000,
            "log_every": 50,
        },
    }
