"""Is a rerun the same run? Two fold datasets shard by shard, and two training runs (or a run and
a bundle) stage by stage: how many arrays are bit-identical and the largest difference.

`make train` from an empty `$FFAN_HOME` on one machine should regenerate the cached dataset and
retrain every stage exactly; across machines the random episodes are known to drift in the last
digits (docs/models.md, "The default run"). This prints which.

    python experiments/tools/compare_runs.py --data DATA_A DATA_B
    python experiments/tools/compare_runs.py --runs RUN_A RUN_B [--stages flownet,picknet]

(DATA: a `folds-HASH` directory; RUN: a `runs/NAME-HASH` directory or a bundle such as
checkpoints/ffan.) One JSON line per shard or stage, then a summary line.
"""

import argparse
import glob
import json
import os
import sys

import numpy as np


def compare_data(a: str, b: str) -> list[dict]:
    from ffan_jax.data.shards import read_shard

    names_a = {os.path.basename(p) for p in glob.glob(os.path.join(a, "*.npz"))}
    names_b = {os.path.basename(p) for p in glob.glob(os.path.join(b, "*.npz"))}
    out = []
    for name in sorted(names_a | names_b):
        if name not in names_a or name not in names_b:
            out.append({"shard": name, "missing_in": "A" if name not in names_a else "B"})
            continue
        xa, _ = read_shard(os.path.join(a, name))
        xb, _ = read_shard(os.path.join(b, name))
        same, worst = 0, 0.0
        for k in sorted(set(xa) | set(xb)):
            if k not in xa or k not in xb or xa[k].shape != xb[k].shape:
                worst = float("inf")
                continue
            if np.array_equal(xa[k], xb[k], equal_nan=xa[k].dtype.kind == "f"):
                same += 1
            elif xa[k].dtype.kind in "fiu":
                d = np.abs(xa[k].astype(np.float64) - xb[k].astype(np.float64))
                worst = max(worst, float(np.nanmax(d)))
            else:
                worst = float("inf")
        keys = len(set(xa) | set(xb))
        out.append({"shard": name, "arrays": keys, "identical": same, "max_abs_diff": worst})
    return out


def _leaves(run: str, stage: str) -> list[np.ndarray]:
    import jax
    from flax import nnx

    from ffan_jax.train.trainer import load_trained

    model, _ = load_trained(os.path.join(run, stage), stage)
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))]


def compare_runs(a: str, b: str, stages: list[str]) -> list[dict]:
    out = []
    for stage in stages:
        if not all(os.path.isdir(os.path.join(r, stage)) for r in (a, b)):
            out.append(
                {
                    "stage": stage,
                    "missing": [r for r in (a, b) if not os.path.isdir(os.path.join(r, stage))],
                }
            )
            continue
        la, lb = _leaves(a, stage), _leaves(b, stage)
        if len(la) != len(lb) or any(x.shape != y.shape for x, y in zip(la, lb, strict=True)):
            out.append({"stage": stage, "same_structure": False})
            continue
        same = sum(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))
        worst = max(float(np.max(np.abs(x - y))) for x, y in zip(la, lb, strict=True))
        out.append({"stage": stage, "arrays": len(la), "identical": same, "max_abs_diff": worst})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--data", nargs=2, metavar=("A", "B"))
    g.add_argument("--runs", nargs=2, metavar=("A", "B"))
    ap.add_argument("--stages", default="flownet,align_flownet,picknet")
    args = ap.parse_args(argv)
    if args.data:
        for d in args.data:
            if not os.path.isdir(d):
                raise SystemExit(f"no dataset directory {d}")
        rows = compare_data(*args.data)
    else:
        rows = compare_runs(*args.runs, [s for s in args.stages.split(",") if s])
    for r in rows:
        print(json.dumps(r))
    complete = [r for r in rows if "identical" in r]
    print(
        json.dumps(
            {
                "compared": len(complete),
                "missing": len(rows) - len(complete),
                "all_identical": bool(complete)
                and len(complete) == len(rows)
                and all(r["identical"] == r["arrays"] for r in complete),
                "max_abs_diff": max((r["max_abs_diff"] for r in complete), default=None),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
