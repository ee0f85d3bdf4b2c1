"""A diagnostic bundle: a new FlowNet with an existing bundle's PickNet.

The PickNet was trained on its own FlowNet's predicted flow, so `ffan eval` refuses a bundle
whose FlowNet config differs from the one the PickNet saw. This tool builds such a bundle on
purpose, to measure what a new FlowNet alone changes in closed loop before PickNet is retrained
on it: OUT/flownet is the run's latest FlowNet, OUT/picknet the bundle's, with its config's
FlowNet section replaced and the swap recorded in OUT/bundle.json. Not for shipping.
The bundle's alignment FlowNet (align_flownet/) and policy.json are copied when it has them,
so the swap changes the second pass alone. RUN/flownet may be any FlowNet stage with the
bundle FlowNet's model config (an `align_flownet` stage that fine-tuned it, for instance).

Usage: python experiments/tools/swap_flownet.py RUN/flownet checkpoints/ffan OUT
then:  ffan eval --set aligned --method ffan-noalign,ffan-gt --ckpt OUT --iterations 1
"""

import argparse
import json
import os
import shutil

from flax import nnx

from ffan_jax.checkpoints import load_trained, manager, save_params


def main(flownet_dir: str, bundle: str, out: str) -> None:
    if os.path.exists(out):
        raise SystemExit(f"{out} exists; choose a new directory")
    shutil.copytree(os.path.join(bundle, "picknet"), os.path.join(out, "picknet"))
    if os.path.isdir(os.path.join(bundle, "align_flownet")):
        shutil.copytree(os.path.join(bundle, "align_flownet"), os.path.join(out, "align_flownet"))
    if os.path.exists(os.path.join(bundle, "policy.json")):
        shutil.copy2(os.path.join(bundle, "policy.json"), os.path.join(out, "policy.json"))
    step = manager(flownet_dir).latest_step()
    model, cfg = load_trained(flownet_dir, "flownet", step)
    dst = os.path.join(out, "flownet")
    os.makedirs(dst)
    for name in ("config.json", "metrics.jsonl"):
        shutil.copy2(os.path.join(flownet_dir, name), os.path.join(dst, name))
    save_params(dst, step, nnx.split(model)[1])
    path = os.path.join(out, "picknet", "config.json")
    with open(path) as f:
        pcfg = json.load(f)
    trained_on = pcfg.get("flownet")
    pcfg["flownet"] = cfg["flownet"]
    with open(path, "w") as f:
        json.dump(pcfg, f, indent=1, sort_keys=True)
    with open(os.path.join(out, "bundle.json"), "w") as f:
        json.dump(
            {
                "flownet": {"run": os.path.abspath(flownet_dir), "step": step},
                "picknet": {"bundle": os.path.abspath(bundle), "trained_on_flownet": trained_on},
                "note": "diagnostic swap (experiments/tools/swap_flownet.py), not for shipping",
            },
            f,
            indent=1,
        )
    print(json.dumps({"out": out, "flownet_step": step}))


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("flownet_dir")
    ap.add_argument("bundle")
    ap.add_argument("out")
    a = ap.parse_args()
    main(a.flownet_dir, a.bundle, a.out)
