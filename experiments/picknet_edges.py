"""`make train`'s experiment until 2026-12-21 (narrow_folds.py) with relative-position edge
features in PickNet's GAT encoder, as in the FlowNets (models/picknet.py). Everything else the
same; one arm of the PickNet A/B in docs/models.md ("PickNet"), trained beside the default's
FlowNets:

    ffan train --config picknet_edges --resume --host-devices 1 --run-dir RUN \\
        --reuse flownet=checkpoints/ffan/flownet \\
        --reuse align_flownet=checkpoints/ffan/align_flownet

Recorded beside `checkpoints/ffan` of 2026-12-18 (folds up to 50%, as narrow_folds.py);
`--reuse` refuses today's bundle, whose FlowNets saw folds up to 60%: take that one from
git (`git worktree add OLD 3987de5`, then `--reuse flownet=OLD/checkpoints/ffan/flownet`).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "narrow_folds", "picknet_edges")
    cfg["picknet"]["model"]["edge_features"] = True
    return cfg
