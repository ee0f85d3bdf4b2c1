"""The FabricFlowNet baseline: FFN's FlowNet then PickNet, on the same fold data as FFAN.

facts.md section 1 gives FFN's recipe: FlowNetS filters [8, 16, 32, 64, 128], Adam at 1e-3,
batch 32, +-5 deg / +-5 px scene augmentation, PickNet on predicted flow with the
permutation-min BCE. Differences, for CPU time: 64 x 64 images (8.4 mm/px; FFN 200 px at
2.7 mm/px) and a few thousand steps, not 300 epochs.

`train_shards: 79` trains on the same shards as the simulator-only FFAN checkpoint that was
bundled until 2026-12-16 (experiments/sim_only.py). Today's FFAN (experiments/default.py)
pretrains its FlowNet on procedural folds as well; the README's Results say which data each
method saw.
"""


def get_config() -> dict:
    return {
        "name": "ffn",
        "seed": 0,
        "data": {
            "dir": "datasets/folds",
            "grid": 25,
            "episodes": {"train": 2500, "val": 125, "test": 125},
            "train_shards": 79,
        },
        "ffn_flownet": {
            "model": {"image_size": 64},
            "batch_size": 32,
            "lr": 1e-3,
            "warmup_steps": 100,
            "steps": 3000,
            # FFN: +-5 deg and +-5 px at 2.7 mm/px, the whole scene moved together.
            "augment": {"max_angle_deg": 5.0, "max_translation": 0.0135},
            "eval_every": 250,
            "ckpt_every": 250,
            "log_every": 25,
        },
        "ffn_picknet": {
            "model": {"image_size": 64, "width": 32},
            "batch_size": 32,
            "lr": 1e-3,
            "warmup_steps": 100,
            "steps": 1500,
            "flow_input": "predicted",
            "label_sigma_px": 3.0,  # Gaussian labels on the 16 x 16 cell grid (4 px cells)
            "gaussian_sigma_px": 2.4,  # PickNet2's channel at pick 1: 2 cm, as FFAN's
            "pick_weight": 1.0,  # FFN: plain BCE
            "eval_every": 250,
            "ckpt_every": 250,
            "log_every": 25,
        },
    }
