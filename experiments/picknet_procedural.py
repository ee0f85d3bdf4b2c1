"""`make train`'s experiment (default.py) with PickNet also trained on procedural folds: each
such sample is a single fold of the flat or folded cloth with the grasp that makes it (pick 1
the flap's tip, pick 2 the far end of its outer edge when that lies 8 cm or more away;
`ffan_jax.data.procedural.procedural_pick_samples`), drawn inside the train step, and
PickNet's input is the FlowNet's predicted flow on it, as on the simulator's samples. The
first `pretrain_steps` are all procedural, then a `fraction` of each batch; the same 5,000
steps, seed, dataset and FlowNets as the default. One arm of the PickNet A/B in
docs/models.md ("Procedural picks"), trained beside the default's PickNet stage:

    ffan data generate --config default
    for c in default picknet_procedural; do
      ffan train --config $c --resume --host-devices 1 --run-dir RUN-$c \\
          --reuse flownet=checkpoints/ffan/flownet \\
          --reuse align_flownet=checkpoints/ffan/align_flownet &
    done; wait
"""

from ffan_jax.config import derive_config

WIDE = {"fraction": [0.1, 0.6], "corner_fraction": [0.1, 0.6]}


def get_config() -> dict:
    cfg = derive_config(__file__, "default", "picknet_procedural")
    cfg["picknet"]["procedural"] = {
        "fraction": 0.5,
        "pretrain_steps": 2000,
        "generator": dict(WIDE),
    }
    return cfg
