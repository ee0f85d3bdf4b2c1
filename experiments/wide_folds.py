"""`make train`'s experiment as it was until 2026-12-21 (experiments/narrow_folds.py, folds
of 10-50% of the cloth) with the procedural folds of both FlowNet stages reaching 60% of the
cloth (`fraction` and `corner_fraction` (0.1, 0.6)), everything else the same: the full run
behind the fine-tuning A/B of docs/models.md ("The largest fold"), whose widened arm took the
aligned set from 5.22 to 4.98 aligned mm. Since 2026-12-21 default.py has this range, so the
two configs differ in their names alone (and their cached runs in their hashes), and `make
train`'s run reproduced this one's rows to the digit. It uses `make train`'s cached dataset and trains
PickNet on its own FlowNet's flow:

    ffan data generate --config default
    ffan train --config wide_folds --resume --host-devices 2
    ffan bundle runs/wide_folds --out OUT --choose-k 1,2,3,4 --choose-alignment --keep-identity
"""

from ffan_jax.config import derive_config

WIDE = {"fraction": [0.1, 0.6], "corner_fraction": [0.1, 0.6]}


def get_config() -> dict:
    cfg = derive_config(__file__, "narrow_folds", "wide_folds")
    for stage in ("flownet", "align_flownet"):
        cfg[stage]["procedural"]["generator"] = dict(WIDE)
    return cfg
