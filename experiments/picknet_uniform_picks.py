"""`make train`'s experiment until 2026-12-21 (narrow_folds.py) with the simulator data's picks
drawn near a cloth corner half the time (`data.action.corner_prob` 0.5, FFN's protocol: 0.9),
otherwise anywhere on the cloth. Everything else the same; one arm of the PickNet A/B in
docs/models.md ("PickNet"), trained beside the default's FlowNets (only the data and PickNet are
new):

    ffan train --config picknet_uniform_picks --resume --host-devices 1 --run-dir RUN \\
        --reuse flownet=checkpoints/ffan/flownet \\
        --reuse align_flownet=checkpoints/ffan/align_flownet

Recorded beside `checkpoints/ffan` of 2026-12-18 (folds up to 50%, as narrow_folds.py);
`--reuse` refuses today's bundle, whose FlowNets saw folds up to 60%: take that one from
git (`git worktree add OLD 3987de5`, then `--reuse flownet=OLD/checkpoints/ffan/flownet`).
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "narrow_folds", "picknet_uniform_picks")
    cfg["data"]["action"] = {**cfg["data"].get("action", {}), "corner_prob": 0.5}
    return cfg
