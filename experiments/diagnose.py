"""Why the simulator-data FlowNets failed (docs/models.md, "Why the simulator-data runs
failed"): the simulator-only regime's FlowNet (experiments/sim_only.py) for 3,000 steps on the
default experiment's cached dataset, one suspect changed per arm with `--set`:

    ffan train --config diagnose --stage flownet --host-devices 2                       # D0 as bundled
    ... --set flownet.augment.rotate=false                                              # D1 aligned goals
    ... --set flownet.augment.relabel=false                                             # D2 no relabelling
    ... --set flownet.augment.rotate=false --set flownet.pick_weight=1.0                # D3 no pick weight
    ... --set flownet.augment.rotate=false --set data.max_episode_step=0                # D4 from flat only
    ... --set flownet.augment.rotate=false --set flownet.lr=3e-4                        # D5 lower LR
    ... --set flownet.augment.rotate=false --set flownet.procedural.fraction=0.5        # D6 more samples

Each arm's run lives in the cache under its own config hash.
"""

import os

from ffan_jax.config import load_config


def get_config() -> dict:
    here = os.path.dirname(os.path.abspath(__file__))
    sim = load_config(os.path.join(here, "sim_only.py"))
    default = load_config(os.path.join(here, "default.py"))
    flownet = dict(sim["flownet"], steps=3000, eval_every=500, ckpt_every=500)
    flownet["augment"] = dict(flownet["augment"], relabel=True)
    flownet["procedural"] = {"fraction": 0.0, "pretrain_steps": 0, "generator": {}}
    data = dict(default["data"], max_episode_step=None)
    return {"name": "diagnose", "seed": 0, "data": data, "flownet": flownet}
