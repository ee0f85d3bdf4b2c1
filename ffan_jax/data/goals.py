"""Evaluation goal sets: scripted folds of the flat cloth, made in the simulator.

- `aligned`: 40 single-step goals from flat, each one scripted bimanual or single-arm action:
  one corner in (12), opposite corners in (4), triangle (4), corner to edge (4), and per side
  half fold, third and quarter side folds and double corner (16).
- `easy` / `medium` / `hard`: the same goals, each goal cloud rotated about the vertical axis
  through its centre by a seeded random angle in +-5, +-45 and 0-360 deg, plus a translation of
  up to 2 cm in x and y. The start state stays the flat cloth.
- `multistep`: 2-3 action goals (all-corners-in needs two actions with two arms), each with its
  sub-goals.

Every set is one `.npz` under `datasets/goals/`, rebuilt bit for bit by `build_goal_sets`.
Actions are stored as 3D pick and place points (NaN rows for an inactive arm) and as the pick
vertex indices.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable

import numpy as np

from ffan_jax.data.shards import ShardError, read_shard, write_shard
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.geometry import rotate_xy
from ffan_jax.sim.cloth import ClothConfig, ClothSim, simulator_record

__all__ = [
    "GOAL_SETS",
    "GoalSet",
    "build_goal_sets",
    "goal_set_from_scripts",
    "load_goal_set",
    "scripted_goals",
]

GOAL_SETS = ("aligned", "easy", "medium", "hard", "multistep")
ROTATION_RANGES = {"easy": (-5.0, 5.0), "medium": (-45.0, 45.0), "hard": (0.0, 360.0)}
ROTATION_SEEDS = {"easy": 101, "medium": 202, "hard": 303}
MAX_TRANSLATION = 0.02  # m


@dataclasses.dataclass
class GoalSet:
    """G goals of up to S steps. Arrays are padded to S steps; `num_steps[g]` are valid."""

    name: str
    names: np.ndarray  # (G,) str
    start: np.ndarray  # (G, N, 3) start positions (flat cloth)
    goals: np.ndarray  # (G, S, N, 3) sub-goal positions; goals[g, num_steps[g] - 1] is final
    pick: np.ndarray  # (G, S, 2, 3) scripted pick points, NaN for an inactive arm
    place: np.ndarray  # (G, S, 2, 3) scripted place points
    pick_vertex: np.ndarray  # (G, S, 2) int, -1 for an inactive arm
    num_steps: np.ndarray  # (G,) int
    rotation_deg: np.ndarray  # (G,) goal rotation about its centre (0 for aligned)
    translation: np.ndarray  # (G, 2) goal translation in m
    grid: int

    @property
    def final_goals(self) -> np.ndarray:
        """(G, N, 3) the last sub-goal of each goal."""
        return self.goals[np.arange(len(self.names)), self.num_steps - 1]

    def save(self, path: str) -> None:
        """Write atomically and byte-deterministically (positions as float32)."""
        arrays = {}
        for f in dataclasses.fields(self):
            if f.name in _META_FIELDS:
                continue
            v = np.asarray(getattr(self, f.name))
            arrays[f.name] = v.astype(np.float32) if v.dtype == np.float64 else v
        meta = {
            "kind": "goal_set",
            "name": self.name,
            "grid": int(self.grid),
            "names": [str(n) for n in self.names],
        }
        write_shard(path, arrays, meta)


_META_FIELDS = ("name", "grid", "names")


def subset(gs: GoalSet, index) -> GoalSet:
    """The goals `index` (int array) of a set, in that order."""
    index = np.asarray(index, dtype=np.int64)
    if index.size and (index.min() < 0 or index.max() >= len(gs.names)):
        raise InputError(f"goal index outside the set's {len(gs.names)} goals")
    return dataclasses.replace(
        gs,
        **{
            f.name: np.asarray(getattr(gs, f.name))[index]
            for f in dataclasses.fields(gs)
            if f.name not in ("name", "grid")
        },
    )


def load_goal_set(path: str) -> GoalSet:
    """Load a goal set, raising a clear error naming the file if it is missing or corrupt."""
    if not os.path.exists(path):
        raise MissingFileError(f"goal set {path} not found; run `ffan goals build`")
    keys = tuple(f.name for f in dataclasses.fields(GoalSet) if f.name not in _META_FIELDS)
    arrays, meta = read_shard(path, keys=keys)
    if meta.get("kind") != "goal_set":
        raise ShardError(f"{path} is not a goal set")
    return GoalSet(
        name=meta["name"], grid=int(meta["grid"]), names=np.array(meta["names"]), **arrays
    )


# ---------------------------------------------------------------------------- scripted actions
Action = tuple[list[tuple[int, int]], list[tuple[float, float]]]  # picks (i, j), places (x, y)


def _lerp(a, b, s):
    return (a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]))


def scripted_goals(grid: int) -> dict[str, list[Action]]:
    """Named goal scripts: each is a list of actions, each action a list of pick vertices (i, j)
    and the matching place points (x, y) in metres."""
    r = grid - 1
    h = 0.145  # half side, m
    corners = {"x-y-": (0, 0), "x-y+": (0, r), "x+y-": (r, 0), "x+y+": (r, r)}
    xy = {k: (-h + i * 2 * h / r, -h + j * 2 * h / r) for k, (i, j) in corners.items()}
    opposite = {"x-y-": "x+y+", "x+y+": "x-y-", "x-y+": "x+y-", "x+y-": "x-y+"}
    sides = {  # side name: its two corners, and the direction into the cloth
        "x-": (("x-y-", "x-y+"), (1, 0)),
        "x+": (("x+y-", "x+y+"), (-1, 0)),
        "y-": (("x-y-", "x+y-"), (0, 1)),
        "y+": (("x-y+", "x+y+"), (0, -1)),
    }
    g: dict[str, list[Action]] = {}
    for c in corners:
        for s, tag in ((1.0, "centre"), (0.5, "half"), (0.25, "quarter")):
            g[f"one-corner-in-{tag}-{c}"] = [([corners[c]], [_lerp(xy[c], (0, 0), s)])]
    for a, b in (("x-y-", "x+y+"), ("x-y+", "x+y-")):
        for s, tag in ((0.9, "meet"), (0.5, "half")):
            g[f"opposite-corners-in-{tag}-{a}"] = [
                (
                    [corners[a], corners[b]],
                    [_lerp(xy[a], (0, 0), s), _lerp(xy[b], (0, 0), s)],
                )
            ]
    for c in corners:
        g[f"triangle-{c}"] = [([corners[c]], [xy[opposite[c]]])]
    for c in corners:  # corner to the midpoint of the far side along x
        far = xy[opposite[c]]
        g[f"corner-to-edge-{c}"] = [([corners[c]], [(far[0], 0.0)])]
    for name, ((c1, c2), d) in sides.items():
        pick = [corners[c1], corners[c2]]
        shift = lambda c, f, d=d: (xy[c][0] + d[0] * f, xy[c][1] + d[1] * f)  # noqa: E731
        g[f"half-fold-{name}"] = [(pick, [shift(c1, 2 * h), shift(c2, 2 * h)])]
        g[f"side-fold-third-{name}"] = [(pick, [shift(c1, 2 * h / 3), shift(c2, 2 * h / 3)])]
        g[f"side-fold-quarter-{name}"] = [(pick, [shift(c1, h / 2), shift(c2, h / 2)])]
        # Double corner: both corners of a side in towards the centre line.
        g[f"double-corner-{name}"] = [
            (pick, [_lerp(xy[c1], (0, 0), 0.6), _lerp(xy[c2], (0, 0), 0.6)])
        ]
    return g


def multistep_goals(grid: int) -> dict[str, list[Action]]:
    single = scripted_goals(grid)
    r = grid - 1
    c = {"x-y-": (0, 0), "x-y+": (0, r), "x+y-": (r, 0), "x+y+": (r, r)}
    corners_in = [
        ([c["x-y-"], c["x+y+"]], [(-0.02, -0.02), (0.02, 0.02)]),
        ([c["x-y+"], c["x+y-"]], [(-0.02, 0.02), (0.02, -0.02)]),
    ]
    return {
        "all-corners-in": corners_in,
        "all-corners-in-then-half-fold": corners_in
        + [([(0, r // 2), (r // 4, r // 2)], [(0.0, 0.07), (-0.03, 0.07)])],
        "half-fold-then-half-fold": single["half-fold-x-"]
        + [([(r, 0), (r // 2 + 1, 0)], [(0.145, 0.145), (0.0, 0.145)])],
        "triangle-then-triangle": single["triangle-x-y-"] + [([c["x-y+"]], [(0.145, -0.145)])],
    }


def _execute(sim: ClothSim, script: list[Action], name: str = "script"):
    """Run a script from flat; returns per-step goals, pick/place points and pick vertices.
    A grasp that lets go (`ClothConfig.grasp_max_force`) makes no goal: it raises."""
    sim.reset()
    start = sim.positions()
    goals, picks, places, verts = [], [], [], []
    for pick_ij, place_xy in script:
        pos = sim.positions()
        pick = np.full((2, 3), np.nan)
        place = np.full((2, 3), np.nan)
        pv = np.full(2, -1)
        for k, ((i, j), (x, y)) in enumerate(zip(pick_ij, place_xy, strict=True)):
            v = i * sim.cfg.grid + j
            pv[k] = v
            pick[k] = pos[v]
            place[k] = (x, y, 0.0)
        res = sim.pick_and_place(pick, place)
        if res.slipped.any():
            raise InputError(
                f"goal {name!r}, action {len(goals)}: the grasp of arm(s) "
                f"{np.flatnonzero(res.slipped).tolist()} let go (pulled harder than "
                f"{sim.cfg.resolved_grasp_max_force} N), so the fold is not the script's; "
                "shorten the move or raise grasp_max_force"
            )
        goals.append(sim.positions())
        picks.append(pick)
        places.append(place)
        verts.append(pv)
    return start, goals, picks, places, verts


def _assemble(name, scripts, sim, progress) -> GoalSet:
    rows = []
    for goal_name, script in scripts.items():
        rows.append((goal_name, *_execute(sim, script, goal_name)))
        if progress:
            progress()
    g, s = len(rows), max(len(r[2]) for r in rows)
    n = sim.num_vertices
    out = GoalSet(
        name=name,
        names=np.array([r[0] for r in rows]),
        start=np.stack([r[1] for r in rows]),
        goals=np.zeros((g, s, n, 3)),
        pick=np.full((g, s, 2, 3), np.nan),
        place=np.full((g, s, 2, 3), np.nan),
        pick_vertex=np.full((g, s, 2), -1),
        num_steps=np.array([len(r[2]) for r in rows]),
        rotation_deg=np.zeros(g),
        translation=np.zeros((g, 2)),
        grid=sim.cfg.grid,
    )
    for gi, (_, _, goals, picks, places, verts) in enumerate(rows):
        k = len(goals)
        out.goals[gi, :k] = goals
        out.goals[gi, k:] = goals[-1]
        out.pick[gi, :k], out.place[gi, :k], out.pick_vertex[gi, :k] = picks, places, verts
    return out


def goal_set_from_scripts(
    name: str,
    scripts: dict[str, list[Action]],
    grid: int = 25,
    progress: Callable[[], None] | None = None,
) -> GoalSet:
    """A goal set of your own folds: each script (a list of actions, each a list of pick
    vertices (i, j) and the matching place points (x, y) in metres, as `scripted_goals`) run
    from flat in the default simulator at this grid. Used for goal sets beyond the committed
    ones (`experiments/tools/other_fold_goals.py`)."""
    if not scripts:
        raise InputError("no scripts given")
    for goal, script in scripts.items():
        if not script:
            raise InputError(f"script {goal!r} has no actions")
        for k, (picks, places) in enumerate(script):
            if not 1 <= len(picks) <= 2 or len(picks) != len(places):
                raise InputError(
                    f"script {goal!r}, action {k}: 1 or 2 picks with one place each, got "
                    f"{len(picks)} picks and {len(places)} places"
                )
            ij = np.asarray(picks)
            if ij.shape[-1] != 2 or np.any(ij < 0) or np.any(ij >= grid):
                raise InputError(
                    f"script {goal!r}, action {k}: pick vertices (i, j) must lie in "
                    f"[0, {grid}), got {np.asarray(picks).tolist()}"
                )
            if not np.all(np.isfinite(np.asarray(places, dtype=float))):
                raise InputError(f"script {goal!r}, action {k}: places must be finite")
    sim = ClothSim(ClothConfig(grid=grid))
    try:
        return _assemble(name, scripts, sim, progress)
    finally:
        sim.close()


def rotated(aligned: GoalSet, name: str) -> GoalSet:
    """The aligned set with each goal rotated about its centre and translated (seeded)."""
    lo, hi = ROTATION_RANGES[name]
    rng = np.random.default_rng(ROTATION_SEEDS[name])
    g = len(aligned.names)
    deg = rng.uniform(lo, hi, size=g)
    trans = rng.uniform(-MAX_TRANSLATION, MAX_TRANSLATION, size=(g, 2))
    goals = aligned.goals.copy()
    for gi in range(g):
        for si in range(goals.shape[1]):
            x = aligned.goals[gi, si]
            goals[gi, si] = rotate_xy(x, np.deg2rad(deg[gi]), x[:, :2].mean(0), trans[gi])
    return dataclasses.replace(aligned, name=name, goals=goals, rotation_deg=deg, translation=trans)


def build_goal_sets(
    out_dir: str = "datasets/goals",
    grid: int = 25,
    sets: tuple[str, ...] = GOAL_SETS,
    progress: Callable[[], None] | bool | None = None,
) -> dict[str, str]:
    """Build the goal sets deterministically; returns {set name: path}. progress() is called
    after each goal; True draws a progress bar."""
    if progress is True:
        import sys

        from tqdm import tqdm

        total = len(scripted_goals(grid)) + (4 if "multistep" in sets else 0)
        with tqdm(total=total, desc="goals build", unit="goal", file=sys.stderr) as bar:
            return build_goal_sets(out_dir, grid, sets, progress=lambda: bar.update(1))
    unknown = set(sets) - set(GOAL_SETS)
    if unknown:
        raise InputError(f"unknown goal sets {sorted(unknown)}; choose from {list(GOAL_SETS)}")
    os.makedirs(out_dir, exist_ok=True)
    cfg = ClothConfig(grid=grid)
    sim = ClothSim(cfg)
    paths = {}
    if any(s in sets for s in ("aligned", "easy", "medium", "hard")):
        aligned = _assemble("aligned", scripted_goals(grid), sim, progress)
        for name in ("aligned", "easy", "medium", "hard"):
            if name in sets:
                gs = aligned if name == "aligned" else rotated(aligned, name)
                paths[name] = os.path.join(out_dir, f"{name}.npz")
                gs.save(paths[name])
    if "multistep" in sets:
        ms = _assemble("multistep", multistep_goals(grid), sim, progress)
        paths["multistep"] = os.path.join(out_dir, "multistep.npz")
        ms.save(paths["multistep"])
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(
            {
                # Every simulator setting, the MuJoCo version and SIM_REVISION.
                "cloth": simulator_record(cfg),
                "rotation_ranges_deg": ROTATION_RANGES,
                "rotation_seeds": ROTATION_SEEDS,
                "max_translation_m": MAX_TRANSLATION,
            },
            f,
            indent=1,
            sort_keys=True,
        )
    sim.close()
    return paths
