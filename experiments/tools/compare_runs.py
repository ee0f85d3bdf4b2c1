"""Is a rerun the same run? Two fold datasets shard by shard, and two training runs (or a run and
a bundle) stage by stage: how many arrays are bit-identical and the largest difference.

`make train` from an empty `$FFAN_HOME` on one machine should regenerate the cached dataset and
retrain every stage exactly; across machines the random episodes are known to drift in the last
digits (docs/models.md, "The default run"). This prints which.

    python experiments/tools/compare_runs.py --data DATA_A DATA_B
    python experiments/tools/compare_runs.py --runs RUN_A RUN_B [--stages flownet,picknet]

(DATA: a `folds-HASH` directory; RUN: a `runs/NAME-HASH` directory or a bundle such as
checkpoints/ffan.) One JSON line per shard or stage, then a summary line; the exit status is 0
when everything compared is identical and nothing is missing, 1 otherwise.
"""

import argparse
import glob
import json
import os
import sys

import numpy as np


def compare_data(a: str, b: str) -> list[dict]:
    from ffan_jax.data.shards import read_shard

    names = {}
    for d in (a, b):
        if not os.path.isdir(d):
            raise FileNotFoundError(f"no dataset directory {d}")
        names[d] = {os.path.basename(p) for p in glob.glob(os.path.join(d, "*.npz"))}
        if not names[d]:
            raise FileNotFoundError(f"no shards (*.npz) in {d}")
    out = []
    for name in sorted(names[a] | names[b]):
        if name not in names[a] or name not in names[b]:
            out.append({"shard": name, "missing_in": "A" if name not in names[a] else "B"})
            continue
        xa, _ = read_shard(os.path.join(a, name))
        xb, _ = read_shard(os.path.join(b, name))
        same, worst, unlike = 0, 0.0, []
        for k in sorted(set(xa) | set(xb)):
            if k not in xa or k not in xb or xa[k].shape != xb[k].shape:
                unlike.append(k)  # in one shard only, or of another shape
            elif np.array_equal(xa[k], xb[k], equal_nan=xa[k].dtype.kind == "f"):
                same += 1
            elif xa[k].dtype.kind in "fiub":
                d = np.abs(xa[k].astype(np.float64) - xb[k].astype(np.float64))
                worst = max(worst, float(np.nanmax(d)))
            else:
                unlike.append(k)
        row = {"shard": name, "arrays": len(set(xa) | set(xb)), "identical": same}
        row["max_abs_diff"] = worst
        if unlike:
            row["not_comparable"] = unlike
        out.append(row)
    return out


def _leaves(run: str, stage: str) -> list[np.ndarray]:
    import jax
    from flax import nnx

    from ffan_jax.checkpoints import load_trained

    model, _ = load_trained(os.path.join(run, stage), stage)
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))]


def compare_runs(a: str, b: str, stages: list[str]) -> list[dict]:
    for r in (a, b):
        if not os.path.isdir(r):
            raise FileNotFoundError(f"no run or bundle directory {r}")
    out = []
    for stage in stages:
        missing = [r for r in (a, b) if not os.path.isdir(os.path.join(r, stage))]
        if missing:
            out.append({"stage": stage, "missing": missing})
            continue
        la, lb = _leaves(a, stage), _leaves(b, stage)
        if len(la) != len(lb) or any(x.shape != y.shape for x, y in zip(la, lb, strict=True)):
            out.append({"stage": stage, "arrays": len(la), "identical": 0, "same_structure": False})
            continue
        same = sum(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))
        worst = max(float(np.max(np.abs(x - y))) for x, y in zip(la, lb, strict=True))
        out.append({"stage": stage, "arrays": len(la), "identical": same, "max_abs_diff": worst})
    return out


def summary(rows: list[dict]) -> dict:
    """The last line: how many rows compared, how many were missing on one side, and whether
    every compared array is identical (false when anything is missing or not comparable)."""
    complete = [r for r in rows if "identical" in r]
    return {
        "compared": len(complete),
        "missing": len(rows) - len(complete),
        "all_identical": bool(complete)
        and len(complete) == len(rows)
        and all(r["identical"] == r["arrays"] and "not_comparable" not in r for r in complete),
        "max_abs_diff": max((r.get("max_abs_diff", 0.0) for r in complete), default=None),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--data", nargs=2, metavar=("A", "B"))
    g.add_argument("--runs", nargs=2, metavar=("A", "B"))
    ap.add_argument("--stages", default="flownet,align_flownet,picknet")
    args = ap.parse_args(argv)
    try:
        if args.data:
            rows = compare_data(*args.data)
        else:
            rows = compare_runs(*args.runs, [s for s in args.stages.split(",") if s])
    except (FileNotFoundError, ValueError) as e:  # a wrong directory or a bad shard: one line
        raise SystemExit(f"error: {e}") from None
    for r in rows:
        print(json.dumps(r))
    last = summary(rows)
    print(json.dumps(last))
    return 0 if last["all_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
