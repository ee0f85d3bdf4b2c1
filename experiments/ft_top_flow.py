"""An A/B of the FlowNet's pick weighting on procedural folds (docs/models.md, "The flow at the
picks"): `make train`'s FlowNet (taken from the bundle with `--reuse`) fine-tuned for 1,500
more steps on aligned procedural folds, through the `align_flownet` stage's `init`, with the
loss's pick weight on each fold's most-moved vertices (`top_flow_weight` 0.9: flow at least 90%
of the sample's largest; `ffan_jax.train.losses.flow_loss`). The control arm is the same run
with `--set align_flownet.top_flow_weight=0.0`:

    ffan train --config ft_top_flow --stage align_flownet --host-devices 1 --run-dir RUN \\
        --reuse flownet=checkpoints/ffan/flownet [--set align_flownet.top_flow_weight=0.0]

Recorded beside `checkpoints/ffan` of 2026-12-18 (folds up to 50%, as narrow_folds.py);
`--reuse` refuses today's bundle, whose FlowNets saw folds up to 60%: take that one from
git (`git worktree add OLD 3987de5`, then `--reuse flownet=OLD/checkpoints/ffan/flownet`).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "narrow_folds", "ft_top_flow")
    a = cfg["align_flownet"]
    a["augment"] = {"rotate": False, "max_angle_deg": 180.0, "max_translation": 0.02}
    a.update(steps=1500, lr=3e-4, warmup_steps=100, eval_every=500, ckpt_every=500)
    a["top_flow_weight"] = 0.9
    return cfg
