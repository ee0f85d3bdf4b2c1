"""Two closed-loop runs of one goal set, goal by goal: how far their per-goal figures lie apart
(mean and largest absolute difference, how many are identical), on all goals both ran or, with
`--kept`, only on those the first run kept as given (`est_rotation_deg` exactly 0, as the
identity check writes). Run on FFAN and FFAN without alignment, it measures what float
rounding alone moves in closed loop (README, "Against the targets", FFAN-GT).

With `--top N` it also prints the N goals where run B is furthest above run A (aligned mm),
with each run's arms and the goal's rotation error (also modulo 90 deg): run on a goal set's aligned
and hard runs, where the hard set's excess comes from.

With `--by-turn` (run A a goal set's aligned run, run B its turned set's): B's excess over A
grouped by how many quarter turns B's fit is off, and for the goals fitted a half turn off,
A's figure for the goal, for its half-turned partner in A (the goal whose name has x- and x+,
y- and y+ swapped: the same fold turned by 180 deg) and B's.

Usage: python experiments/tools/run_spread.py RUN_A RUN_B [--kept] [--top N] [--by-turn]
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
    ap.add_argument("--top", type=int, default=0, help="print the N goals B is furthest above A")
    ap.add_argument("--by-turn", action="store_true", help="B's excess by its fits' quarter turns")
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
    worst = sorted(goals, key=lambda g: float(a[g]["aligned_mm"]) - float(b[g]["aligned_mm"]))
    for g in worst[: max(args.top, 0)]:
        print(json.dumps({"goal": g, **{k: _goal_row(r[g]) for k, r in (("a", a), ("b", b))}}))
    if args.by_turn:
        _by_turn(a, b, goals)


def _partner(name: str) -> str:
    """The committed goals' name of the same fold turned by 180 deg: x-/x+ and y-/y+ swapped."""
    swap = {"x-": "x+", "x+": "x-", "y-": "y+", "y+": "y-"}
    out, i = "", 0
    while i < len(name):
        out, i = (
            (out + swap[name[i : i + 2]], i + 2)
            if name[i : i + 2] in swap
            else (out + name[i], i + 1)
        )
    return out


def _by_turn(a: dict, b: dict, goals: list) -> None:
    aligned = {g: float(a[g]["aligned_mm"]) for g in a}
    groups, half = {}, []
    for g in goals:
        err = float(b[g]["est_rotation_deg"]) - float(b[g]["goal_rotation_deg"])
        k = int(round(((err + 180.0) % 360.0 - 180.0) / 90.0)) % 4
        groups.setdefault(k, []).append(float(b[g]["aligned_mm"]) - aligned[g])
        if k == 2 and _partner(g) in aligned:
            half.append((aligned[g], aligned[_partner(g)], float(b[g]["aligned_mm"])))
    for k, v in sorted(groups.items()):
        print(
            json.dumps(
                {
                    "quarter_turns_off": k,
                    "goals": len(v),
                    "mean_excess_mm": round(float(np.mean(v)), 2),
                }
            )
        )
    if half:
        m = np.mean(half, axis=0)
        print(
            json.dumps(
                {
                    "half_turned_with_partner": len(half),
                    "a_mm": round(float(m[0]), 2),
                    "a_partner_mm": round(float(m[1]), 2),
                    "b_mm": round(float(m[2]), 2),
                }
            )
        )


def _goal_row(r: dict) -> dict:
    """One goal's aligned mm, arms and rotation error, also modulo 90 deg (the cloth's
    symmetry: a fit a quarter or half turn off aligns an equivalent goal)."""
    err = float(r["est_rotation_deg"]) - float(r["goal_rotation_deg"])
    return {
        "aligned_mm": round(float(r["aligned_mm"]), 2),
        "arms": int(r["arms"]),
        "rotation_error_deg": round((err + 180.0) % 360.0 - 180.0, 2),
        "rotation_error_mod90_deg": round((err + 45.0) % 90.0 - 45.0, 2),
    }


if __name__ == "__main__":
    main()
