"""FlowNet pretrained on procedural folds alone (`ffan_jax.data.procedural`): no simulator
data, fresh samples drawn inside every train step, aligned goals (the policy's second pass).

`ffan train --config procedural --stage flownet --host-devices 2` needs no dataset; the
committed goal sets' pairs are validated at every `eval_every` (docs/models.md, "Procedural
pretraining").
"""


def get_config() -> dict:
    return {
        "name": "procedural",
        "seed": 0,
        "data": {"dir": "datasets/folds", "grid": 25},
        "flownet": {
            "model": {"width": 64, "heads": 4, "query_block": 125, "transformer": "cross"},
            "batch_size": 8,
            "lr": 1e-3,
            "warmup_steps": 200,
            "steps": 24000,
            "pick_weight": 10.0,
            # Passes of Alg. 1 unrolled in training (the loss averages over them); 1 = none.
            "unroll": 1,
            "augment": {"rotate": False, "max_angle_deg": 180.0, "max_translation": 0.02},
            # Every sample procedural (fraction 1): `generator` holds ProceduralConfig fields
            # ({} = its defaults).
            "procedural": {"fraction": 1.0, "pretrain_steps": 0, "generator": {}},
            "eval_every": 1000,
            "ckpt_every": 1000,
            "log_every": 50,
        },
    }
