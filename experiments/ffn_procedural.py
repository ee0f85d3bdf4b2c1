"""The FabricFlowNet baseline offered FFAN's data (issue: a fair comparison): FFN's FlowNet on
the procedural folds of `make train`'s FlowNet (`experiments/default.py`: folds of 10-60% of
the cloth; until 2026-12-23 this config took `narrow_folds.py`'s 10-50%), rasterised to depth
images inside the train step (`ffn_flownet.procedural`), 192,000 samples (6,000 steps of batch
32): as many as FFAN's FlowNet saw until 2026-12-18 (24,000 steps of 8), and more than its
16,000 steps of 8 since; then FFN's PickNet on `default.py`'s cached simulator dataset, as
FFAN's PickNet. The other FFN variant, `experiments/ffn.py` (`checkpoints/ffn`), trained on
2,510 simulator samples alone.

    ffan data generate --config default        # the cached dataset (make train makes it too)
    ffan train --config ffn_procedural --resume --host-devices 2
    ffan bundle runs/ffn_procedural --out checkpoints/ffn_procedural
"""

import os

from ffan_jax.config import load_config


def get_config() -> dict:
    here = os.path.dirname(os.path.abspath(__file__))
    ffn = load_config(os.path.join(here, "ffn.py"))
    default = load_config(os.path.join(here, "default.py"))
    flownet = dict(ffn["ffn_flownet"], steps=6000, eval_every=500, ckpt_every=500)
    flownet["procedural"] = dict(default["flownet"]["procedural"])
    return {
        "name": "ffn_procedural",
        "seed": 0,
        "data": dict(default["data"]),
        "ffn_flownet": flownet,
        "ffn_picknet": dict(ffn["ffn_picknet"]),
    }
