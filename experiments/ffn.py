"""The FabricFlowNet baseline: FFN's FlowNet then PickNet, on the same fold data as FFAN.

FFN's published recipe (docs/ffn.md): FlowNetS filters [8, 16, 32, 64, 128], Adam at 1e-3,
batch 32, +-5 deg / +-5 px scene augmentation, PickNet on predicted flow with the
permutation-min BCE. Differences, for CPU time: 64 x 64 images (8.4 mm/px; FFN 200 px at
2.7 mm/px) and a few thousand steps, not 300 epochs.

Its data: 632 training episodes (79 shards of 8, about 2,500 samples) and 125 validation
episodes, in the cache (`ffan data generate --config ffn`). An episode is drawn from its own
index, so these are the first 632 episodes of the 2,500-episode dataset of `make data`, on
whose first 79 shards the simulator-only FFAN checkpoint bundled until 2026-12-16 trained
(experiments/sim_only.py) and FFN trained until the stability settings became the
simulator's defaults (2026-12-24). Today's FFAN (experiments/default.py) pretrains its FlowNet
on procedural folds as well; the README's Results say which data each method saw.
"""


def get_config() -> dict:
    return {
        "name": "ffn",
        "seed": 0,
        "data": {
            "dir": "cache",
            "grid": 25,
            "episodes": {"train": 632, "val": 125, "test": 0},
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
