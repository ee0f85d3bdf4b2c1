"""`make train`'s experiment until 2026-12-21 (narrow_folds.py) with PickNet's `global_context`
on: its head also sees the cloud's feature maximum over the nodes (models/picknet.py).
Everything else the same; one arm of the PickNet A/B in docs/models.md ("PickNet"), trained
beside the default's FlowNets:

    ffan train --config picknet_global --resume --host-devices 1 --run-dir RUN \\
        --reuse flownet=checkpoints/ffan/flownet \\
        --reuse align_flownet=checkpoints/ffan/align_flownet

Recorded beside `checkpoints/ffan` of 2026-12-18 (folds up to 50%, as narrow_folds.py);
`--reuse` refuses today's bundle, whose FlowNets saw folds up to 60%: take that one from
git (`git worktree add OLD 3987de5`, then `--reuse flownet=OLD/checkpoints/ffan/flownet`).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "narrow_folds", "picknet_global")
    cfg["picknet"]["model"]["global_context"] = True
    return cfg
