"""`ffan bundle RUN --out DIR`: copy a trained run's final checkpoints into a small, committable
checkpoint directory (DIR/{flownet,picknet}), with each stage's config, metrics and curves.

Only the latest step of each stage is kept; the copy loads with `load_trained` exactly as the
run does, and `ffan eval --ckpt DIR` uses it.
"""

from __future__ import annotations

import json
import os
import shutil

from ffan_jax.train.trainer import STAGES, _manager

__all__ = ["bundle_run"]

KEEP = ("config.json", "metrics.jsonl", "curves.png")


def bundle_run(run_dir: str, out_dir: str) -> dict:
    """Returns {stage: step} of the checkpoints copied."""
    steps = {}
    for stage in STAGES:
        src = os.path.join(run_dir, stage)
        if not os.path.exists(os.path.join(src, "config.json")):
            raise FileNotFoundError(f"no trained {stage} stage at {src} (missing config.json)")
        step = _manager(src).latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {src}/checkpoints")
        dst = os.path.join(out_dir, stage)
        if os.path.exists(dst):
            shutil.rmtree(dst)
        os.makedirs(os.path.join(dst, "checkpoints"))
        for name in KEEP:
            if os.path.exists(os.path.join(src, name)):
                shutil.copy2(os.path.join(src, name), os.path.join(dst, name))
        shutil.copytree(
            os.path.join(src, "checkpoints", str(step)),
            os.path.join(dst, "checkpoints", str(step)),
        )
        steps[stage] = step
    with open(os.path.join(out_dir, "bundle.json"), "w") as f:
        json.dump({"run": run_dir, "steps": steps}, f, indent=1, sort_keys=True)
    return steps
