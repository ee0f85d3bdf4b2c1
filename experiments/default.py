"""The default FFAN experiment (`make train`), sized for 2 h on a 2-core CPU (docs/models.md,
"The default run"):

1. a small simulator dataset in the cache (`data.dir: "cache"`, i.e.
   `$FFAN_HOME/datasets/folds-HASH`; 200 / 20 / 20 episodes of 3-5 random actions);
2. FlowNet pretrained on procedural folds drawn inside the train step (no simulator data;
   `flownet.procedural`; folds of 10-60% of the cloth since 2026-12-21, `WIDE`), aligned
   goals, with relative-position edge features in its GAT encoder (`model.edge_features`;
   the paper's plain GAT is `experiments/plain_gat.py`), validated at every `eval_every` on
   the data's validation split and on the committed goal sets' pairs;
3. the alignment's own FlowNet (`align_flownet`): that FlowNet fine-tuned on procedural folds
   whose goals are turned by up to 10 deg and moved by up to 5 cm, the poses the policy's
   rotation search gives it (docs/models.md, "Two FlowNets");
4. PickNet on the simulator data, with FlowNet's predicted flow as its input.

The run lives in `$FFAN_HOME/runs/default-HASH` (linked from `runs/default`), so a deleted
checkout loses neither the data nor the run, and `make train` resumes both.
"""

# transformer: "cross" (one cross-attention, the benchmark peer's architecture) or "dcp" (DCP's
# Transformer: self-attention on each cloud, then cross-attention).
# edge_features: each GAT layer also sees its mesh edges' relative positions (docs/models.md,
# "Relative-position edge features"); False is the paper's plain GAT.
MODEL = {
    "width": 64,
    "heads": 4,
    "query_block": 125,
    "transformer": "cross",
    "edge_features": True,
}

# The procedural folds of both FlowNet stages: a fold (and a corner fold) moves 10-60% of the
# cloth's vertices. The generator's own default is 10-50%, the range of every run recorded
# before it (experiments/narrow_folds.py).
WIDE = {"fraction": [0.1, 0.6], "corner_fraction": [0.1, 0.6]}


def get_config() -> dict:
    return {
        "name": "default",
        "seed": 0,
        "data": {
            "dir": "cache",
            "grid": 25,
            # Episodes per split (3-5 samples each): about 23 min of generation on 2 cores.
            "episodes": {"train": 200, "val": 20, "test": 20},
        },
        "flownet": {
            "model": dict(MODEL),
            "batch_size": 8,
            "lr": 1e-3,
            "warmup_steps": 200,
            # 16,000 steps (not the earlier 24,000) to fit 2 h with the data and PickNet on a
            # slower 2-core machine; the edge features reach the plain GAT's 24,000-step error
            # by then (docs/models.md, "The default run").
            "steps": 16000,
            "pick_weight": 10.0,
            # Passes of Alg. 1 unrolled in training (the loss averages over them); 1 = none.
            "unroll": 1,
            # Aligned goals: the policy's second pass, which sets every place point, is an
            # aligned pair (docs/models.md, "Procedural pretraining").
            "augment": {"rotate": False, "max_angle_deg": 180.0, "max_translation": 0.02},
            # Every sample a fresh procedural fold (fraction 1). A fraction below 1 after
            # `pretrain_steps` mixes in simulator samples (fine-tuning); `generator` holds
            # ProceduralConfig fields ({} = its defaults). WIDE: folds up to 60% of the cloth,
            # not the generator's 50% (experiments/narrow_folds.py; docs/models.md, "The
            # largest fold").
            "procedural": {"fraction": 1.0, "pretrain_steps": 0, "generator": dict(WIDE)},
            "eval_every": 1000,
            "ckpt_every": 1000,
            "log_every": 50,
        },
        "align_flownet": {
            # Starts from the trained flownet stage (same model), the policy's alignment
            # (first pass) runs it, and flownet keeps the second pass and the shape rounds.
            "init": "flownet",
            "model": dict(MODEL),
            "batch_size": 8,
            "lr": 3e-4,
            "warmup_steps": 100,
            "steps": 1000,
            "pick_weight": 10.0,
            "unroll": 1,
            # Near-aligned goals: the search's candidate at the right angle is off by up to half
            # its 15 deg step, and placed by its outline, centimetres from the fold's pose.
            "augment": {
                "rotate": True,
                "max_angle_deg": 10.0,
                "max_translation": 0.05,
                "relabel": False,
                "aligned_fraction": 0.0,
            },
            "procedural": {"fraction": 1.0, "pretrain_steps": 0, "generator": dict(WIDE)},
            "eval_every": 500,
            "ckpt_every": 500,
            "log_every": 50,
        },
        "picknet": {
            "model": {"width": 64, "heads": 4},
            "batch_size": 8,
            # 1e-4: at 1e-3 (a controlled 8,000-step A/B) the second pick was better on
            # validation and the first worse, and the aligned set's closed loop worse
            # (docs/models.md, "PickNet").
            "lr": 1e-4,
            "warmup_steps": 200,
            # 5,000 (earlier 8,000): the 8,000-step run's first pick was within one
            # validation sample of its last by step 5,000 (docs/models.md, "PickNet").
            "steps": 5000,
            "flow_input": "predicted",  # FFN trains PickNet on FlowNet's predicted flow; or "gt"
            "label_sigma": 0.01,
            "gaussian_sigma": 0.02,
            "pick_weight": 10.0,
            "eval_every": 1000,
            "ckpt_every": 500,
            "log_every": 50,
        },
    }
