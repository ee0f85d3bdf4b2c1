"""FlowNet with DCP's Transformer as T (docs/models.md, "FlowNet's transformer: an A/B"): the
simulator-only experiment's (sim_only.py) FlowNet with `transformer: "dcp"` and 8,000 steps, on the same shards.
Its control is the same run with the default `"cross"`:

    ffan train --config dcp --stage flownet --host-devices 2
    ffan train --config dcp --stage flownet --host-devices 2 --run-dir runs/dcp-control \
        --set flownet.model.transformer=cross
"""

import os

from ffan_jax.config import load_config


def get_config() -> dict:
    here = os.path.dirname(os.path.abspath(__file__))
    cfg = load_config(os.path.join(here, "sim_only.py"))
    cfg.pop("config_path")  # the loader records this file's own path instead
    cfg["name"] = "dcp"
    cfg["flownet"]["model"]["transformer"] = "dcp"
    cfg["flownet"].update(steps=8000)
    return cfg
