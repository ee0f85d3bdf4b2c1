"""The simulator-only regime: the experiment behind the checkpoint bundled until 2026-12-16
(then `experiments/bundled.py`), kept to reproduce and diagnose it (docs/models.md, "Why the
simulator-data runs failed"). FlowNet and PickNet train on the 2,500-episode simulator dataset
in `datasets/folds` alone, with 70% of the goals rotated by up to +-180 deg, shortened to one
2-core session (measured: 36 min of FlowNet, 10 min of PickNet). It trains on whatever shards
exist when it starts; the data event at the top of each stage's metrics.jsonl records how many.

`make train-sim-only` runs it.
"""

from ffan_jax.data.generate import DataConfig


def get_config() -> dict:
    made = DataConfig()  # `make data` makes datasets/folds with the generator's defaults
    return {
        "name": "sim_only",
        "seed": 0,
        "data": {
            "dir": "datasets/folds",
            "grid": made.grid,
            "episodes": dict(made.episodes),
        },
        "flownet": {
            "model": {"width": 64, "heads": 4, "query_block": 125, "transformer": "cross"},
            "batch_size": 8,
            "lr": 1e-3,
            "warmup_steps": 200,
            "steps": 18000,
            "pick_weight": 10.0,
            # Goals rotated uniformly in +-180 deg, except a fraction left aligned.
            "augment": {
                "rotate": True,
                "max_angle_deg": 180.0,
                "max_translation": 0.02,
                "aligned_fraction": 0.3,
            },
            "eval_every": 1000,
            "ckpt_every": 500,
            "log_every": 50,
        },
        "picknet": {
            "model": {"width": 64, "heads": 4},
            "batch_size": 8,
            "lr": 1e-4,
            "warmup_steps": 200,
            "steps": 4000,
            "flow_input": "predicted",
            "label_sigma": 0.01,
            "gaussian_sigma": 0.02,
            "pick_weight": 10.0,
            "eval_every": 1000,
            "ckpt_every": 500,
            "log_every": 50,
        },
    }
