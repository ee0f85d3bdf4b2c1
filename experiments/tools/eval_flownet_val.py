"""Validation flow error of a trained FlowNet, with aligned and rotated (+-180 deg) goals,
against the zero-flow baseline on the same targets, for K = 1..4 iterations of Alg. 1.
(`ffan paper fig6` plots the same rows.)

Usage: python experiments/tools/eval_flownet_val.py runs/default/flownet [--k 1,2,3,4]
"""

import argparse
import json

from ffan_jax.train.flow_eval import validation_flow_error


def main(run_dir: str, ks: list[int]) -> None:
    for row in validation_flow_error(run_dir, ks):
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--k", default="1,2,3,4")
    a = ap.parse_args()
    main(a.run_dir, [int(x) for x in a.k.split(",")])
