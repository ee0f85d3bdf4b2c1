"""Two closed-loop runs of one goal set, goal by goal: how far their per-goal figures lie apart
(mean and largest absolute difference, how many are identical), on all goals both ran or, with
`--kept`, only on those the first run kept as given (`est_rotation_deg` exactly 0, as the
identity check writes). Run on FFAN and FFAN without alignment, it measures what float
rounding alone moves in closed loop (README, "Against the targets", FFAN-GT).

Usage: python experiments/tools/run_spread.py RUN_A RUN_B [--kept]
(RUN: an `ffan eval --out` directory's SET-METHOD folder, e.g. results/paper/runs/aligned-ffan)
"""

import argparse
import csv
import json
import os

import numpy as np


def rows(run: str) -> dict:
    path = os.path.join(run, "goals.csv")
    if not os.path.exists(path):
        raise SystemExit(f"error: {path} not found (an `ffan eval` SET-METHOD folder has one)")
    with open(path) as f:
        return {r["goal"]: r for r in csv.DictReader(f)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_a")
    ap.add_argument("run_b")
    ap.add_argument("--kept", action="store_true", help="only goals run A kept as given")
    args = ap.parse_args()
    a, b = rows(args.run_a), rows(args.run_b)
    goals = [g for g in a if g in b and (not args.kept or float(a[g]["est_rotation_deg"]) == 0.0)]
    if not goals:
        raise SystemExit("error: the two runs share no goal (with --kept: none kept as given)")
    out = {"goals": len(goals)}
    for metric in ("particle_mm", "aligned_mm"):
        x = np.array([float(a[g][metric]) for g in goals])
        y = np.array([float(b[g][metric]) for g in goals])
        d = np.abs(x - y)
        out[metric] = {
            "mean_a": round(float(x.mean()), 3),
            "mean_b": round(float(y.mean()), 3),
            "mean_abs_diff": round(float(d.mean()), 2),
            "max_abs_diff": round(float(d.max()), 2),
            "identical": int((d == 0).sum()),
        }
    # The alignment each run applied (its fitted rotation, deg): a near-identity fit that moves a
    # goal by a few mm in closed loop is the closed loop's sensitivity, not the alignment's error.
    for name, r in (("rotation_deg_a", a), ("rotation_deg_b", b)):
        rot = np.abs([float(r[g]["est_rotation_deg"]) for g in goals])
        out[name] = {
            "median_abs": round(float(np.median(rot)), 4),
            "max_abs": round(float(rot.max()), 4),
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
