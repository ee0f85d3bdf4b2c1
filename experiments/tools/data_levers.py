"""Measure the data generator's physics levers (issue 15, item 3) on the generator's own actions.

The cases are every action of the first `--episodes` training episodes of `ffan bench data`
(DataConfig seed 1234): the state before each action is saved with `get_state`, so every lever
replays exactly the same actions from exactly the same states. Per lever it prints one JSON line:
- `seconds_first` / `seconds_later`: summed wall seconds of the actions from flat and from a
  folded state, on one core;
- `ratio_vs_default`: its total seconds against the median of the default runs (the first and
  the last lever, both the defaults, measured in the same run);
- `physics_share`: the part of those seconds spent inside `mujoco.mj_step`; the rest is the
  primitive's Python control, the most that `mujoco.rollout` for the settle phase or several
  episodes per process could save;
- `steps`, `settle_steps`: physics steps taken; `slipped_actions`: actions in which a grasp
  let go (`ClothConfig.grasp_max_force`);
- `state_mm_median` / `state_mm_max`: mean vertex distance of each action's end state from the
  default's (how much the lever changes the data);
- `half_fold_worst_corner_mm`: `ffan bench sim`'s fold-accuracy figure with the lever, at 25
  and 32 (the target is at most 15 mm).
A lever that fails (an XML the schema refuses, a diverged action) prints its error instead.

    python experiments/tools/data_levers.py --episodes 3

The levers are model patches (XML attributes, `mjOption` fields, solver iterations after the
release) and `ClothConfig` fields (the settle criterion, the gripper speed, the stability
settings, the integration step, the solver and the friction cone); none of the patches is a
setting of the package.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import mujoco
import numpy as np

from ffan_jax.data.actions import sample_action
from ffan_jax.data.generate import DataConfig
from ffan_jax.sim.bench import time_half_fold
from ffan_jax.sim.cloth import (
    LEGACY_OVERRIDES,
    STABILITY_OVERRIDES,
    ClothConfig,
    ClothSim,
    SimulationDiverged,
    build_mjcf,
)

# The stability settings as they were until 2026-12-24 (docs/simulator.md, "Stability settings").
FIRST_STABILITY = {
    **STABILITY_OVERRIDES,
    "table_solimp": (0.95, 0.99, 0.001),
    "substep_travel": math.inf,
    "substep_solref": None,
}


class _LeverSim(ClothSim):
    """ClothSim with a patched model: XML rewrites, mjOption fields, and optionally fewer
    solver iterations in the settle phase (after the grasps are released)."""

    def __init__(self, cfg, xml=(), opt=None, settle_iterations=None):
        super().__init__(cfg)
        text = build_mjcf(cfg)
        for old, new in xml:
            if old not in text:
                raise ValueError(f"{old!r} is not in the MJCF")
            text = text.replace(old, new)
        if xml:
            self.model = mujoco.MjModel.from_xml_string(text)
            self.data = mujoco.MjData(self.model)
            self.reset()
        for k, v in (opt or {}).items():
            setattr(self.model.opt, k, v)
        self._iterations = int(self.model.opt.iterations)
        self._settle_iterations = settle_iterations
        self.physics_seconds = 0.0  # wall seconds inside mj_step

    def _step(self, where, grippers=None):
        if self._settle_iterations is not None:
            settle = where == "settle"
            self.model.opt.iterations = self._settle_iterations if settle else self._iterations
        t0 = time.perf_counter()
        super()._step(where, grippers)
        self.physics_seconds += time.perf_counter() - t0


SELF = 'selfcollide="auto"'
LEVERS = {
    "default": {},
    "selfcollide bvh": {"xml": [(SELF, 'selfcollide="bvh"')]},
    "selfcollide sap": {"xml": [(SELF, 'selfcollide="sap"')]},
    "selfcollide narrow": {"xml": [(SELF, 'selfcollide="narrow"')]},
    "internal collision": {"xml": [(SELF, SELF + ' internal="true"')]},
    "activelayers 0": {"xml": [(SELF, SELF + ' activelayers="0"')]},
    # MuJoCo 4's penalty flex contacts outside the constraint solver; they need the discrete
    # integrator, which refuses edge damping.
    "passive flex contact": {
        "xml": [
            (SELF, SELF + ' passive="true"'),
            ('integrator="implicitfast"', 'integrator="discrete"'),
            ('damping="0.002" ', ""),
        ]
    },
    "frictionless self-contact (condim 1)": {"xml": [('condim="3"', 'condim="1"')]},
    "CG tolerance 3e-4": {"opt": {"tolerance": 3e-4}},
    "line-search tolerance 0.1": {"opt": {"ls_tolerance": 0.1}},
    "settle iterations 40": {"settle_iterations": 40},
    "settle speed 0.1 m/s": {"cfg": {"settle_speed": 0.1}},
    "settle min steps 5": {"cfg": {"settle_min_steps": 5}},
    # The primitive's gripper speed (FFN's protocol: 5 mm per step, 0.5 m/s): fewer steps in the
    # lift, carry and lower phases, if the cloth follows as well.
    "gripper speed 0.75 m/s": {"cfg": {"speed": 0.75}},
    "gripper speed 1 m/s": {"cfg": {"speed": 1.0}},
    # Issue 15 item 1's fix (vertical drag, a stiffer table, grasps that slip, sub-steps with a
    # short table contact near the table): its speed.
    "stability settings": {"cfg": dict(STABILITY_OVERRIDES)},
    # The first stability settings (until 2026-12-24: the first three alone, the table at
    # 0.95, 0.99), which docs/data.md's lever table measured.
    "first stability settings": {"cfg": dict(FIRST_STABILITY)},
    "first stability settings + gripper speed 0.75 m/s": {
        "cfg": {**FIRST_STABILITY, "speed": 0.75}
    },
    "first stability settings + gripper speed 1 m/s": {"cfg": {**FIRST_STABILITY, "speed": 1.0}},
    # Sub-steps near the table with a stiffer table still, the table keeping the cloth's contact
    # time constant in them (tried on 2026-12-23 and not kept; docs/simulator.md, "Sub-steps
    # near the table").
    "first stability settings + sub-steps + table 0.97": {
        "cfg": {
            **FIRST_STABILITY,
            "table_solimp": (0.97, 0.995, 0.001),
            "substep_travel": 0.0015,
        }
    },
    # The integration step (8 ms at 25 x 25, chosen with `ffan bench sim`): fewer steps for the
    # same gripper path, if the solve per step does not grow and the folds land the same.
    "timestep 10 ms": {"cfg": {"timestep": 0.010}},
    "timestep 12 ms": {"cfg": {"timestep": 0.012}},
    # The constraint solver and friction cone (CG and elliptic cones by default).
    "solver Newton": {"cfg": {"solver": "Newton"}},
    "solver PGS": {"cfg": {"solver": "PGS"}},
    "pyramidal cones": {"cfg": {"cone": "pyramidal"}},
    "default again": {},
}


def _cases(episodes: int, base: dict):
    dc = DataConfig(seed=1234)
    sim = ClothSim(ClothConfig(grid=dc.grid, **base))
    out = []
    for e in range(episodes):
        rng = np.random.default_rng([dc.seed, 0, e])
        sim.reset()
        for step in range(int(rng.integers(dc.action.min_actions, dc.action.max_actions + 1))):
            _, pick, place = sample_action(rng, sim.positions(), dc.grid, dc.action)
            out.append((step, sim.get_state(), pick, place))
            sim.pick_and_place(pick, place)
    sim.close()
    return out


def _measure(name, lever, cases, reference):
    cfg = ClothConfig(grid=25, **lever.get("cfg", {}))
    kw = {k: lever[k] for k in ("xml", "opt", "settle_iterations") if k in lever}
    row = {"lever": name}
    try:
        sim = _LeverSim(cfg, **kw)
    except (ValueError, mujoco.FatalError) as e:
        return {**row, "error": str(e).splitlines()[0]}
    secs = {"first": 0.0, "later": 0.0}
    steps = settle = slipped = split = 0
    ends = []
    for step, state, pick, place in cases:
        sim.set_state(state)
        t0 = time.perf_counter()
        try:
            res = sim.pick_and_place(pick, place)
        except SimulationDiverged as e:
            return {**row, "error": f"action {len(ends)} diverged: {e}"}
        secs["first" if step == 0 else "later"] += time.perf_counter() - t0
        steps += res.steps
        settle += res.settle_steps
        slipped += int(res.slipped.any())
        split += res.split_steps
        ends.append(sim.positions())
    row.update(seconds_first=round(secs["first"], 2), seconds_later=round(secs["later"], 2))
    # The rest is the primitive's Python control (gripper targets, guards, grasp forces): what
    # mujoco.rollout or several episodes per process could at most save.
    row["physics_share"] = round(sim.physics_seconds / (secs["first"] + secs["later"]), 4)
    row.update(steps=steps, settle_steps=settle, slipped_actions=slipped, split_steps=split)
    if reference is not None:
        d = [
            1000 * np.linalg.norm(a - b, axis=1).mean()
            for a, b in zip(ends, reference, strict=True)
        ]
        row.update(state_mm_median=round(float(np.median(d)), 2), state_mm_max=round(max(d), 2))
    folds = {}
    for grid in (25, 32):
        fsim = _LeverSim(ClothConfig(grid=grid, **lever.get("cfg", {})), **kw)
        try:
            folds[grid] = round(max(time_half_fold(fsim.cfg, fsim)["corner_error_mm"]), 1)
        except SimulationDiverged as e:
            folds[grid] = f"diverged: {e}"
        fsim.close()
    row["half_fold_worst_corner_mm"] = folds
    sim.close()
    return row, ends


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--levers", default=",".join(LEVERS), help="comma-separated lever names")
    ap.add_argument(
        "--legacy",
        action="store_true",
        help="the cases and every lever on the simulator before the stability settings became "
        "the defaults (LEGACY_OVERRIDES under each lever's own settings): how the tables "
        "dated before 2026-12-24 were measured",
    )
    args = ap.parse_args()
    base = dict(LEGACY_OVERRIDES) if args.legacy else {}
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be at least 1, got {args.episodes}")
    names = [n.strip() for n in args.levers.split(",")]
    if names[0] != "default":
        raise SystemExit("--levers must start with 'default', the reference of the state change")
    unknown = [n for n in names if n not in LEVERS]
    if unknown:
        raise SystemExit(f"unknown levers {unknown}; choose from {list(LEVERS)}")
    cases = _cases(args.episodes, base)
    print(
        json.dumps({"cases": len(cases), "from_flat": sum(s == 0 for s, *_ in cases)}), flush=True
    )
    reference, rows, default_total = None, [], []
    for name in names:
        lever = dict(LEVERS[name], cfg={**base, **LEVERS[name].get("cfg", {})})
        out = _measure(name, lever, cases, reference)
        if isinstance(out, dict):
            rows.append(out)
            print(json.dumps(out), flush=True)
            continue
        row, ends = out
        if reference is None and name == "default":
            reference = ends
            row.update(state_mm_median=0.0, state_mm_max=0.0)
        if name.startswith("default"):
            default_total.append(row["seconds_first"] + row["seconds_later"])
        rows.append(row)
        print(json.dumps(row), flush=True)
    base = statistics.median(default_total) if default_total else float("nan")
    for row in rows:
        if "seconds_first" in row:
            total = row["seconds_first"] + row["seconds_later"]
            print(json.dumps({"lever": row["lever"], "ratio_vs_default": round(total / base, 3)}))


if __name__ == "__main__":
    main()
