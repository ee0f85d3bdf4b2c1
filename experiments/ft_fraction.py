"""An A/B of the procedural generator's largest fold (docs/models.md, "The largest fold"): the
goal sets' triangle and half folds fold half the cloth, the top of the generator's default
range (`fraction` and `corner_fraction` (0.1, 0.5)), so they lie on the edge of what the FlowNet
was trained on. `make train`'s FlowNet (taken from the bundle with `--reuse`) is fine-tuned for
1,500 more steps on aligned procedural folds with both ranges widened to (0.1, 0.6). The
control arm is `ft_top_flow` with its weighting off, the same steps, lr and seed:

    ffan train --config ft_fraction --stage align_flownet --host-devices 1 --run-dir RUN \\
        --reuse flownet=checkpoints/ffan/flownet
    ffan train --config ft_top_flow --stage align_flownet --host-devices 1 --run-dir CONTROL \\
        --reuse flownet=checkpoints/ffan/flownet --set align_flownet.top_flow_weight=0.0
"""

from ffan_jax.config import derive_config


def get_config() -> dict:
    cfg = derive_config(__file__, "ft_top_flow", "ft_fraction")
    a = cfg["align_flownet"]
    a["top_flow_weight"] = 0.0
    a["procedural"]["generator"] = {"fraction": [0.1, 0.6], "corner_fraction": [0.1, 0.6]}
    return cfg
