"""A goal set that is not in the repo: the committed aligned goals, each turned by a uniform
angle in [0, 360) deg about a random pivot up to `--pivot` m from the goal's centre (not about
the centre, as the committed sets are), then moved by up to `--max-translation` m per axis
(the committed sets: 2 cm). Written as DIR/hard.npz (stored, as the committed sets, as a turn
about the centre plus the equivalent translation), so that

    python experiments/tools/heldout_goals.py --out DIR
    ffan eval --set hard --goals-dir DIR --method ffan,ffan-gt,ffn --ckpt checkpoints/ffan

evaluates it like the hard set.

Usage: python experiments/tools/heldout_goals.py --out DIR [--seed 404] [--pivot 0.1]
    [--max-translation 0.08] [--goals datasets/goals]
"""

import argparse
import dataclasses
import json
import os
import shutil

import numpy as np

from ffan_jax.data.goals import load_goal_set


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--goals", default="datasets/goals")
    ap.add_argument("--seed", type=int, default=404)
    ap.add_argument("--pivot", type=float, default=0.10, help="m, pivot's distance from centre")
    ap.add_argument("--max-translation", type=float, default=0.08, help="m, per axis")
    args = ap.parse_args()
    if args.pivot < 0 or args.max_translation < 0:
        raise SystemExit("error: --pivot and --max-translation must be >= 0")
    aligned = load_goal_set(os.path.join(args.goals, "aligned.npz"))
    rng = np.random.default_rng(args.seed)
    g = len(aligned.names)
    deg = rng.uniform(0.0, 360.0, size=g)
    # The pivot: a uniform direction, a distance up to --pivot.
    phi = rng.uniform(0.0, 2 * np.pi, size=g)
    r = args.pivot * np.sqrt(rng.uniform(0.0, 1.0, size=g))
    offset = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)  # pivot - centre, (G, 2)
    shift = rng.uniform(-args.max_translation, args.max_translation, size=(g, 2))
    goals = aligned.goals.copy()
    trans = np.zeros((g, 2))
    for gi in range(g):
        a = np.deg2rad(deg[gi])
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        # Turning about c + o equals turning about c, then moving by o - R o.
        trans[gi] = offset[gi] - rot @ offset[gi] + shift[gi]
        c = aligned.final_goals[gi][:, :2].mean(0)
        for si in range(goals.shape[1]):
            x = aligned.goals[gi, si]
            goals[gi, si, :, :2] = (x[:, :2] - c) @ rot.T + c + trans[gi]
    held = dataclasses.replace(
        aligned, name="hard", goals=goals, rotation_deg=deg, translation=trans
    )
    os.makedirs(args.out, exist_ok=True)
    held.save(os.path.join(args.out, "hard.npz"))
    shutil.copy2(os.path.join(args.goals, "aligned.npz"), os.path.join(args.out, "aligned.npz"))
    with open(os.path.join(args.out, "heldout.json"), "w") as f:
        json.dump(vars(args), f, indent=1)
    print(json.dumps({"out": args.out, "goals": g, "max_shift_m": float(np.abs(trans).max())}))


if __name__ == "__main__":
    main()
