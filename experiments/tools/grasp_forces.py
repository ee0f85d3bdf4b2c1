"""Peak grasp force per phase of a pick-and-place (issue 15, item 1): how hard folds pull on
the grasps, against the sweep's uniform drags, to set `ClothConfig.grasp_max_force`.

Prints one JSON line per action, with the largest force of either grasp's constraint in each
phase (N) and the lowest vertex (mm): half folds at several grids, the data sampler's actions
(`ffan bench data`'s first episodes, as `data_levers.py` replays them), and the saved sweep
action 937. `--set FIELD=V` runs them under `ClothConfig` overrides, `--legacy` with the
simulator before the stability settings became the defaults (`LEGACY_OVERRIDES`). No grasp
force limit is applied unless given, so the forces are not cut.

    python experiments/tools/grasp_forces.py --grids 12,25,32 --episodes 3

`--goals` measures instead every action of the committed goal sets' scripts (the aligned and
the multi-step folds, run from flat as `ffan goals build` runs them), one line per action,
then the largest pulls and how many actions pull more than 0.05 and 0.1 N and more than the
stability settings' limit:

    python experiments/tools/grasp_forces.py --goals
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ffan_jax.data.actions import sample_action
from ffan_jax.data.generate import DataConfig
from ffan_jax.sim.cloth import (
    LEGACY_OVERRIDES,
    STABILITY_OVERRIDES,
    ClothConfig,
    ClothSim,
    config_overrides,
)
from ffan_jax.sim.folds import half_fold_action

FIXTURE = Path(__file__).parents[2] / "tests" / "data" / "sweep_action_937.npz"


class _ForceSim(ClothSim):
    """ClothSim that records the peak grasp force of each phase."""

    peak: dict

    def _step(self, where, grippers=None):
        super()._step(where, grippers)
        self.peak[where] = max(self.peak.get(where, 0.0), float(self._grasp_forces().max()))


def _run(sim, label, state, pick, place):
    sim.peak = {}
    if state is None:
        sim.reset()
    else:
        sim.set_state(state)
    res = sim.pick_and_place(pick, place)
    print(
        json.dumps(
            {
                "action": label,
                "peak_grasp_force_N": {k: round(v, 3) for k, v in sim.peak.items()},
                "min_z_mm": round(res.min_z * 1000, 2),
            }
        ),
        flush=True,
    )


def _goals(over: dict) -> None:
    from ffan_jax.data.goals import multistep_goals, scripted_goals

    grid = 25
    sim = _ForceSim(ClothConfig(grid=grid, **over))
    peaks = []
    for name, script in {**scripted_goals(grid), **multistep_goals(grid)}.items():
        sim.reset()
        for k, (pick_ij, place_xy) in enumerate(script):
            pos = sim.positions()
            pick, place = np.full((2, 3), np.nan), np.full((2, 3), np.nan)
            for a, ((i, j), (x, y)) in enumerate(zip(pick_ij, place_xy, strict=True)):
                pick[a], place[a] = pos[i * grid + j], (x, y, 0.0)
            _run(sim, f"goal {name} action {k}", sim.get_state(), pick, place)
            peaks.append((round(max(sim.peak.values()), 4), f"{name} action {k}"))
    sim.close()
    peaks.sort(reverse=True)
    print(
        json.dumps(
            {
                "goal_actions": len(peaks),
                "largest_N": peaks[:5],
                "over_0.05_N": sum(p > 0.05 for p, _ in peaks),
                "over_0.1_N": sum(p > 0.1 for p, _ in peaks),
                "stability_limit_N": STABILITY_OVERRIDES["grasp_max_force"],
                "over_stability_limit": sum(
                    p > STABILITY_OVERRIDES["grasp_max_force"] for p, _ in peaks
                ),
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="12,25,32", help="half folds at these grid sides")
    ap.add_argument("--episodes", type=int, default=3, help="data-sampler episodes (25 x 25)")
    ap.add_argument("--legacy", action="store_true", help="under LEGACY_OVERRIDES")
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="FIELD=V")
    ap.add_argument("--goals", action="store_true", help="the goal sets' scripted actions")
    args = ap.parse_args()
    over = {**(LEGACY_OVERRIDES if args.legacy else {}), **config_overrides(args.sets)}
    if "grasp_max_force" not in config_overrides(args.sets):
        over["grasp_max_force"] = float("inf")  # measure the pull, do not cut it
    if args.goals:
        _goals(over)
        return
    for g in (int(x) for x in args.grids.split(",")):
        sim = _ForceSim(ClothConfig(grid=g, **over))
        _run(sim, f"half fold {g}x{g}", None, *half_fold_action(g))
        sim.close()
    sim = _ForceSim(ClothConfig(grid=25, **over))
    dc = DataConfig(seed=1234)
    for e in range(args.episodes):
        rng = np.random.default_rng([dc.seed, 0, e])
        sim.reset()
        for k in range(int(rng.integers(dc.action.min_actions, dc.action.max_actions + 1))):
            _, pick, place = sample_action(rng, sim.positions(), dc.grid, dc.action)
            _run(sim, f"data episode {e} action {k}", sim.get_state(), pick, place)
    d = np.load(FIXTURE)
    _run(sim, "sweep action 937", d["state"], d["pick"], d["place"])
    sim.close()


if __name__ == "__main__":
    main()
