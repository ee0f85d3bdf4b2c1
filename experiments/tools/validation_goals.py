"""Goal sets for choosing a policy setting in closed loop, away from the goal sets it is
reported on: a dataset split's own actions (each sample's observation a start and its next
state the goal, one action away, as in training), or single procedural folds of the flat
cloth (each goal one fold of it, `procedural_pick_samples` with the default config's fold
range and a fixed key of its own).

Usage: python experiments/tools/validation_goals.py --out DIR [--splits val,test] [--steps 0]
       [DATA_DIR]
       python experiments/tools/validation_goals.py --out DIR --procedural N
(DIR/aligned.npz; `ffan eval --set aligned --goals-dir DIR ...` runs it. --steps: the episode
steps kept, a comma list, or "all"; 0 is the action from the flat cloth. DATA_DIR defaults to
the default config's cached dataset.)
"""

import argparse
import os

import numpy as np

from ffan_jax.data.goals import GoalSet
from ffan_jax.data.loader import load_split

PROCEDURAL_KEY = 2027  # pick_flow_input.py's folds use 2026
ROUNDS = 10  # batches of 4 N samples drawn at most, of which the flat starts are kept


def _procedural_rows(n: int, grid: int = 25):
    """n single procedural folds of the flat cloth, with their grasps, as (name, start, goal,
    pick, place, pick_vertex) rows."""
    import jax

    from ffan_jax.config import load_config
    from ffan_jax.data.procedural import procedural_config, procedural_pick_samples
    from ffan_jax.sim.folds import flat_cloth

    gen = load_config("default")["flownet"]["procedural"]["generator"]
    flat = flat_cloth(grid)
    rows, key = [], jax.random.PRNGKey(PROCEDURAL_KEY)
    for _ in range(ROUNDS):
        if len(rows) == n:
            break
        key, sub = jax.random.split(key)
        keys = jax.random.split(sub, 4 * n)
        obs, goal, pv, arms = (
            np.asarray(x) for x in procedural_pick_samples(keys, flat, grid, procedural_config(gen))
        )
        for i in np.flatnonzero(np.abs(obs - flat[None]).max(axis=(1, 2)) == 0):  # from flat
            if len(rows) == n:
                break
            v = np.where(arms[i], pv[i], -1)
            at = np.maximum(v, 0)  # an inactive arm's row is masked by `_write`
            rows.append((f"procedural-{len(rows)}", obs[i], goal[i], obs[i][at], goal[i][at], v))
    if len(rows) < n:
        raise SystemExit(
            f"error: {len(rows)} of {n} procedural samples started flat in {ROUNDS} rounds; "
            "the default config's generator draws too few flat observations"
        )
    return rows, grid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir", nargs="?", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--splits", default="val,test")
    ap.add_argument("--steps", default="0", help='episode steps kept, e.g. "0" or "0,1" or "all"')
    ap.add_argument("--procedural", type=int, default=0, metavar="N", help="N procedural folds")
    args = ap.parse_args()
    if args.procedural < 0 or (args.procedural and args.data_dir is not None):
        raise SystemExit("error: --procedural takes N >= 1 folds, in place of DATA_DIR")
    if args.procedural:
        rows, grid = _procedural_rows(args.procedural)
        _write(rows, grid, args.out, "procedural folds")
        return
    data_dir = args.data_dir
    if data_dir is None:
        from ffan_jax.config import load_config
        from ffan_jax.data import cache as data_cache

        data_dir = data_cache.resolve_data_dir(load_config("default"))["data"]["dir"]
    try:
        steps = None if args.steps == "all" else {int(s) for s in args.steps.split(",")}
    except ValueError:
        raise SystemExit(
            f'error: --steps wants "all" or comma-separated integers, got {args.steps!r}'
        ) from None
    rows, grid = [], None
    for split in args.splits.split(","):
        ds = load_split(data_dir, split)
        grid = ds.grid
        a = ds.arrays
        for i in range(len(a["obs"])):
            if steps is not None and int(a["step"][i]) not in steps:
                continue
            name = f"{split}-ep{int(a['episode'][i])}-step{int(a['step'][i])}"
            rows.append((name, *(np.asarray(a[k][i]) for k in ("obs", "goal", "pick", "place"))))
            rows[-1] += (np.where(a["arms"][i], a["pick_vertex"][i], -1),)
    if not rows:
        raise SystemExit(f"error: no samples of steps {args.steps} in splits {args.splits}")
    _write(rows, grid, args.out, data_dir)


def _write(rows, grid, out, source) -> None:
    g = len(rows)
    gs = GoalSet(
        name="aligned",
        names=np.array([r[0] for r in rows]),
        start=np.stack([r[1] for r in rows]),
        goals=np.stack([r[2] for r in rows])[:, None],
        pick=np.stack([np.where(r[5][:, None] >= 0, r[3], np.nan) for r in rows])[:, None],
        place=np.stack([np.where(r[5][:, None] >= 0, r[4], np.nan) for r in rows])[:, None],
        pick_vertex=np.stack([r[5] for r in rows])[:, None],
        num_steps=np.ones(g, int),
        rotation_deg=np.zeros(g),
        translation=np.zeros((g, 2)),
        grid=grid,
    )
    os.makedirs(out, exist_ok=True)
    gs.save(os.path.join(out, "aligned.npz"))
    print(f"wrote {g} goals to {os.path.join(out, 'aligned.npz')} (from {source})")


if __name__ == "__main__":
    main()
