"""Replay the stability sweep's action 937 (tests/data/sweep_action_937.npz) under simulator
setting overrides, and fold a half fold from flat at several grid sides with the same settings.
Prints one line per override set: the replay's lowest vertex at any step, and where and when
it was seen (phase, vertex, how many vertices lie on top of it, the fastest vertex's speed,
that vertex's fastest descent over its last three steps and the depth that is in one step,
how far it lies from each gripper still holding),
its largest edge stretch (length / rest length) per phase, which arms' grasps slipped
(`ClothConfig.grasp_max_force`), and the half folds' worst corner error.
Used for docs/simulator.md, "Known limits" (issue 15, item 1):

    python experiments/tools/replay_sweep_action.py
    python experiments/tools/replay_sweep_action.py --set grasp_solref=0.04,1.0 \
        --set grasp_solimp=0.9,0.95,0.001

Any other sweep action: `--action N --seed S` replays action N of `ffan sim-sweep --seed S`
(its state rebuilt by rerunning the actions before it in its task of 20), and `--legacy`
applies the simulator before the stability settings became the defaults
(ffan_jax.sim.LEGACY_OVERRIDES, under the --set items) to the state's making and to the
replay, as `ffan sim-sweep --legacy` does:

    python experiments/tools/replay_sweep_action.py --seed 1 --action 1195 --grids ""

`--replay-set FIELD=V` changes a setting for the replay alone (the state is made as the sweep
made it), e.g. a shorter integration step on the very state and action that went deep:

    python experiments/tools/replay_sweep_action.py --seed 2 --action 1972 --grids "" \
        --replay-set timestep=0.004

Usage: replay_sweep_action.py [--set FIELD=V[,V...]]... [--replay-set FIELD=V]...
                              [--grids 25,32,40] [--action N --seed S] [--legacy]
"""

import argparse
import json
from pathlib import Path

import numpy as np

from ffan_jax.data.stability import sweep_action
from ffan_jax.sim import LEGACY_OVERRIDES
from ffan_jax.sim.bench import time_half_fold
from ffan_jax.sim.cloth import ClothConfig, ClothSim, SimulationDiverged, config_overrides

FIXTURE = Path(__file__).resolve().parents[2] / "tests" / "data" / "sweep_action_937.npz"


def _overrides(items) -> dict:
    try:
        return config_overrides(items)
    except (TypeError, ValueError) as e:
        raise SystemExit(str(e)) from None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--grids", default="25,32,40", help='half folds at these grids ("": none)')
    ap.add_argument("--action", type=int, help="a sweep action's index (default: the fixture)")
    ap.add_argument("--seed", type=int, default=0, help="the sweep's seed, with --action")
    ap.add_argument(
        "--legacy", action="store_true", help="the simulator before the stability settings"
    )
    ap.add_argument(
        "--replay-set",
        action="append",
        default=[],
        dest="replay_sets",
        help="FIELD=V for the replay only: the state is made as the sweep made it",
    )
    args = ap.parse_args()
    over = {**(LEGACY_OVERRIDES if args.legacy else {}), **_overrides(args.sets)}
    replay_over = {**over, **_overrides(args.replay_sets)}
    try:
        grids = [int(x) for x in args.grids.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--grids wants comma-separated integers, got {args.grids!r}") from None
    if args.action is None:
        d = dict(np.load(FIXTURE))
        where = {"fixture": FIXTURE.name}
    else:
        try:
            state, pick, place, kind, from_step = sweep_action(
                args.action, seed=args.seed, sim_overrides=over
            )
        except (TypeError, ValueError) as e:
            raise SystemExit(str(e)) from None
        d = {"grid": 25, "state": state, "pick": pick, "place": place}
        where = {"seed": args.seed, "action": args.action, "kind": kind, "from_step": from_step}
    sim = ClothSim(ClothConfig(grid=int(d["grid"]), **replay_over))
    sim.set_state(d["state"])
    e = sim.edges
    flat = sim.flat_positions
    rest = np.linalg.norm(flat[e[:, 0]] - flat[e[:, 1]], axis=1)
    stretch: dict[str, float] = {}
    lowest = {"z_mm": np.inf}
    step = sim._step  # every physics step, settle included (on_step sees lift to hold only)
    dt = sim.cfg.resolved_timestep
    recent: list[np.ndarray] = []  # vertex heights of the last 4 steps, oldest first

    def watched_step(where, grippers=None):
        step(where, grippers)
        p = sim.data.flexvert_xpos[sim._vertadr : sim._vertadr + sim._nvert]
        recent.append(p[:, 2].copy())
        del recent[:-4]
        v = int(np.argmin(p[:, 2]))
        if p[v, 2] * 1000 < lowest["z_mm"]:
            near = np.linalg.norm(p[:, :2] - p[v, :2], axis=1) < 0.01
            # How fast that vertex came down over the last steps, and how far that is in one
            # step: a contact acts from the step after it is found, so a vertex arriving at v
            # passes up to v * dt below the surface before the table pushes back.
            z = np.array([r[v] for r in recent])
            down = float(max(0.0, -np.diff(z).min() / dt)) if len(z) > 1 else 0.0
            grippers = sim.data.mocap_pos[sim._mocap]
            held = sim.data.eq_active[sim._grasp_eq].astype(bool)
            lowest.update(
                z_mm=round(float(p[v, 2]) * 1000, 2),
                phase=where,
                vertex=v,
                vertices_above_within_1cm=int((near & (p[:, 2] > p[v, 2] + 0.002)).sum()),
                fastest_vertex_m_s=round(float(np.abs(sim.data.qvel).max()), 2),
                its_fastest_descent_m_s=round(down, 3),
                mm_per_step_at_it=round(down * dt * 1000, 2),
                held_grippers_xy_mm=[
                    round(float(np.linalg.norm(grippers[k, :2] - p[v, :2])) * 1000, 1)
                    for k in range(2)
                    if held[k]
                ],
            )

    sim._step = watched_step

    def on_step(phase, i, n):
        p = sim.positions()
        s = float((np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1) / rest).max())
        stretch[phase] = round(max(stretch.get(phase, 0.0), s), 2)

    row = {**where, "overrides": over}
    if args.replay_sets:
        row["replay_overrides"] = replay_over
    try:
        res = sim.pick_and_place(d["pick"], d["place"], on_step=on_step)
        p = sim.positions()
        row["replay"] = "ok"
        row["replay_min_z_mm"] = round(res.min_z * 1000, 2)
        row["replay_slipped"] = res.slipped.tolist()  # which arms' grasps let go
        row["replay_steps"] = res.steps
        row["replay_split_steps"] = res.split_steps  # taken as sub-steps (`substep_travel`)
        row["replay_final_stretch"] = round(
            float((np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1) / rest).max()), 2
        )
    except SimulationDiverged as ex:
        row["replay"] = f"diverged: {ex}"
    row["replay_max_stretch_by_phase"] = stretch
    row["replay_lowest"] = lowest  # where and when the lowest vertex was seen
    sim.close()
    for g in grids:
        r = time_half_fold(ClothConfig(grid=g, **replay_over))
        row[f"half_fold_{g}_corner_error_mm"] = round(max(r["corner_error_mm"]), 1)
    print(json.dumps(row))


if __name__ == "__main__":
    main()
