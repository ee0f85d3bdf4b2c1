"""Goal sets of fold types that are not in the repo, built in the simulator from flat.

The committed goals fold along the cloth's axes and diagonals and pick at its corners. These
are drawn at random (seeded) from three other families, in equal shares:
- `oblique-fold-NN`: a straight fold along a line at a uniform angle, 15-45% of the cloth
  folded over; two arms take the flap's two extreme vertices along the line among those at
  least half its depth from it (one arm if they are within 4 grid cells of each other) and
  place them at their reflections across the line;
- `corner-to-point-NN`: one corner to a uniform point of the cloth 8-25 cm away;
- `edge-point-NN`: one arm takes a vertex on a side (not within 3 cells of a corner) and
  places it at its reflection across a line at a uniform angle, 4-14 cm from it.

Writes DIR/aligned.npz, and with `--multistep M` also DIR/multistep.npz: M folds of a folded
cloth, a first action of each family in turn and then a second corner to a random point.
Turn the single folds as the committed hard set is (or about off-centre pivots) with
`heldout_goals.py --goals DIR`:

    python experiments/tools/other_fold_goals.py --out DIR --multistep 12
    python experiments/tools/heldout_goals.py --goals DIR --out DIR-hard --pivot 0 \
        --max-translation 0.02
    ffan eval --set aligned --goals-dir DIR --method ffan,ffan-gt,ffan-noalign,ffn \
        --ckpt checkpoints/ffan
    ffan eval --set multistep --goals-dir DIR --method ffan,ffan-gt,ffn --ckpt checkpoints/ffan
    ffan eval --set hard --goals-dir DIR-hard --method ffan,ffan-gt,ffn --ckpt checkpoints/ffan

Usage: python experiments/tools/other_fold_goals.py --out DIR [--goals 40] [--seed 505]
    [--multistep 0]
"""

import argparse
import json
import os

import numpy as np
from tqdm import tqdm

from ffan_jax.data.goals import goal_set_from_scripts

HALF = 0.145  # m, half the cloth's side (ClothConfig.side / 2)


def _grid_xy(grid: int) -> np.ndarray:
    """(grid * grid, 2) flat vertex positions; vertex k = i * grid + j."""
    t = np.linspace(-HALF, HALF, grid)
    return np.stack(np.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2)


def _reflect(p, n, d):
    return p - 2.0 * (p @ n - d) * n


def _ij(k: int, grid: int) -> tuple[int, int]:
    return int(k // grid), int(k % grid)


def oblique_fold(rng, grid: int):
    xy = _grid_xy(grid)
    while True:
        a = rng.uniform(0.0, 2 * np.pi)  # the flap's side: n points into it
        n = np.array([np.cos(a), np.sin(a)])
        s = xy @ n
        frac = rng.uniform(0.15, 0.45)
        d = np.quantile(s, 1.0 - frac)  # the flap: s > d
        flap = np.flatnonzero(s > d)
        t = np.array([-n[1], n[0]])
        depth = s[flap] - d
        deep = flap[depth >= 0.5 * depth.max()]  # the flap's outer half
        along = xy[deep] @ t
        ends = [deep[np.argmax(along)], deep[np.argmin(along)]]
        places = [_reflect(xy[k], n, d) for k in ends]
        if all(np.abs(p).max() < 0.45 for p in places):
            break
    i0, j0 = _ij(ends[0], grid)
    i1, j1 = _ij(ends[1], grid)
    if max(abs(i0 - i1), abs(j0 - j1)) < 4:
        return [([(i0, j0)], [tuple(places[0])])]
    return [([(i0, j0), (i1, j1)], [tuple(places[0]), tuple(places[1])])]


def corner_to_point(rng, grid: int):
    xy = _grid_xy(grid)
    r = grid - 1
    i, j = [(0, 0), (0, r), (r, 0), (r, r)][rng.integers(4)]
    c = xy[i * grid + j]
    while True:
        p = rng.uniform(-HALF, HALF, 2)
        if 0.08 <= np.linalg.norm(p - c) <= 0.25:
            return [([(i, j)], [tuple(p)])]


def edge_point(rng, grid: int):
    xy = _grid_xy(grid)
    r = grid - 1
    u = int(rng.integers(3, r - 2))
    i, j = [(0, u), (r, u), (u, 0), (u, r)][rng.integers(4)]
    p = xy[i * grid + j]
    while True:
        a = rng.uniform(0.0, np.pi)
        n = np.array([np.cos(a), np.sin(a)])
        dist = rng.uniform(0.02, 0.07)  # half the pick's travel
        if p @ n < 0:
            n = -n
        q = _reflect(p, n, p @ n - dist)
        if np.abs(q).max() < HALF:  # placed on the cloth
            return [([(i, j)], [tuple(q)])]


FAMILIES = {
    "oblique-fold": oblique_fold,
    "corner-to-point": corner_to_point,
    "edge-point": edge_point,
}


def scripts(count: int, seed: int, grid: int) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for k in range(count):
        fam = list(FAMILIES)[k % len(FAMILIES)]
        out[f"{fam}-{k // len(FAMILIES):02d}"] = FAMILIES[fam](rng, grid)
    return out


def two_step_scripts(count: int, seed: int, grid: int) -> dict:
    """Folds of a folded cloth: a first action of each family in turn, then the corner
    farthest (on the grid) from the first action's picks, likely still where it lay, to a
    uniform point 8-25 cm from it. Its own random stream, so the single folds do not change."""
    rng = np.random.default_rng([seed, 1])
    r = grid - 1
    corners = np.array([(0, 0), (0, r), (r, 0), (r, r)])
    out = {}
    for k in range(count):
        fam = list(FAMILIES)[k % len(FAMILIES)]
        first = FAMILIES[fam](rng, grid)
        picks = np.array(first[0][0])
        far = corners[np.argmax(np.abs(corners[:, None] - picks[None]).sum(-1).min(1))]
        i, j = int(far[0]), int(far[1])
        c = _grid_xy(grid)[i * grid + j]
        while True:
            p = rng.uniform(-HALF, HALF, 2)
            if 0.08 <= np.linalg.norm(p - c) <= 0.25:
                break
        out[f"{fam}-then-corner-{k // len(FAMILIES):02d}"] = first + [([(i, j)], [tuple(p)])]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--goals", type=int, default=40)
    ap.add_argument("--seed", type=int, default=505)
    ap.add_argument("--grid", type=int, default=25)
    ap.add_argument(
        "--multistep", type=int, default=0, help="also write this many two-action goals"
    )
    args = ap.parse_args()
    if args.goals < 1 or args.multistep < 0:
        raise SystemExit("error: --goals must be at least 1 and --multistep at least 0")
    sc = scripts(args.goals, args.seed, args.grid)
    with tqdm(total=len(sc), desc="folding goals", unit="goal") as bar:
        gs = goal_set_from_scripts("aligned", sc, args.grid, progress=bar.update)
    os.makedirs(args.out, exist_ok=True)
    gs.save(os.path.join(args.out, "aligned.npz"))
    if args.multistep:
        ms = two_step_scripts(args.multistep, args.seed, args.grid)
        with tqdm(total=len(ms), desc="folding two-step goals", unit="goal") as bar:
            mset = goal_set_from_scripts("multistep", ms, args.grid, progress=bar.update)
        mset.save(os.path.join(args.out, "multistep.npz"))
        sc = {**sc, **ms}
    with open(os.path.join(args.out, "other_folds.json"), "w") as f:
        json.dump({**vars(args), "scripts": sc}, f, indent=1)
    arms = [len(gs.pick_vertex[g, 0][gs.pick_vertex[g, 0] >= 0]) for g in range(len(gs.names))]
    print(
        json.dumps(
            {
                "out": args.out,
                "goals": len(gs.names),
                "two_arm": arms.count(2),
                "multistep": args.multistep,
            }
        )
    )


if __name__ == "__main__":
    main()
