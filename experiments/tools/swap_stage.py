"""A diagnostic bundle: a copy of a bundle with one stage replaced by another stage's model.

An experiment that trains a model further as another stage (`experiments/camera_more.py`,
`experiments/camera_refine.py`: a camera FlowNet trained as `camera_align_flownet`) is measured
in the policy's place for the first: OUT is BUNDLE copied, OUT/STAGE the latest parameters at
SRC (a stage directory; its section in SRC/config.json is its directory's name, or
`--from-stage`), its config.json with that section copied to STAGE's, so that the model is
rebuilt as it was trained. The swap is recorded in OUT/bundle.json. Not for shipping.

Usage: python experiments/tools/swap_stage.py SRC --into BUNDLE --as STAGE --out OUT
"""

import argparse
import json
import os
import shutil

from flax import nnx

from ffan_jax.checkpoints import load_trained, manager, save_params


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src")
    ap.add_argument("--into", required=True, help="the bundle to copy")
    ap.add_argument("--as", dest="stage", required=True, help="the stage SRC replaces")
    ap.add_argument("--out", required=True)
    ap.add_argument("--from-stage", default=None, help="SRC's section (default: its name)")
    a = ap.parse_args()
    src_stage = a.from_stage or os.path.basename(os.path.normpath(a.src))
    if os.path.exists(a.out):
        raise SystemExit(f"{a.out} exists; choose a new directory")
    step = manager(a.src).latest_step()
    if step is None:
        raise SystemExit(f"{a.src} has no checkpoint")
    model, cfg = load_trained(a.src, src_stage, step)
    shutil.copytree(a.into, a.out, ignore=shutil.ignore_patterns(a.stage))
    dst = os.path.join(a.out, a.stage)
    os.makedirs(dst)
    cfg = {**cfg, a.stage: cfg[src_stage]}
    with open(os.path.join(dst, "config.json"), "w") as f:
        json.dump(cfg, f, indent=1, sort_keys=True)
    if os.path.exists(os.path.join(a.src, "metrics.jsonl")):
        shutil.copy2(os.path.join(a.src, "metrics.jsonl"), os.path.join(dst, "metrics.jsonl"))
    save_params(dst, step, nnx.split(model)[1])
    with open(os.path.join(a.out, "bundle.json"), "w") as f:
        note = {
            a.stage: {"run": os.path.abspath(a.src), "stage": src_stage, "step": step},
            "bundle": os.path.abspath(a.into),
            "note": "diagnostic swap (experiments/tools/swap_stage.py), not for shipping",
        }
        json.dump(note, f, indent=1)
    print(json.dumps({"out": a.out, a.stage: step}))


if __name__ == "__main__":
    main()
