"""Probe a lead for issue 15, item 1: the stability sweeps' actions that take a vertex more than
3 mm below the table (docs/simulator.md, "What the tail is made of"), replayed under the
stability settings with each 8 ms step taken as two half steps whenever a vertex within
`--band` of the table comes down faster than `--speed`. Prints one JSON line per action: the
lowest vertex at any (half) step, the steps and how many of them were halved.

    python experiments/tools/adaptive_step.py --actions 1:837,2:1972 --speed 0.3 --band 0.012

Not a setting of the package: its cost on ordinary actions and its fold accuracy are not
measured here.
"""

import argparse
import json

import numpy as np

from ffan_jax.sim import STABILITY_OVERRIDES
from ffan_jax.sim.cloth import ClothConfig, ClothSim
from ffan_jax.sim.stability import sweep_action


class _HalvingSim(ClothSim):
    def __init__(self, cfg, speed, band):
        super().__init__(cfg)
        m = self.model
        self._zdof = m.jnt_dofadr[m.body_jntadr[self._vert_body]] + 2  # each vertex's z slide
        self._dt = float(m.opt.timestep)
        self._speed, self._band = speed, band
        self.steps = self.halved = 0
        self.lowest = np.inf  # m, after every (half) step

    def _z(self):
        return self.data.flexvert_xpos[self._vertadr : self._vertadr + self._nvert, 2]

    def _sub(self, where):
        super()._step(where)
        self.lowest = min(self.lowest, float(self._z().min()))

    def _step(self, where):
        self.steps += 1
        if ((self._z() < self._band) & (self.data.qvel[self._zdof] < -self._speed)).any():
            self.halved += 1
            self.model.opt.timestep = self._dt / 2
            try:
                self._sub(where)
                self._sub(where)
            finally:
                self.model.opt.timestep = self._dt
        else:
            self._sub(where)


def _actions(text: str) -> list[tuple[int, int]]:
    out = []
    for item in text.split(","):
        seed, _, index = item.strip().partition(":")
        try:
            out.append((int(seed), int(index)))
        except ValueError:
            raise SystemExit(f"--actions wants SEED:INDEX[,SEED:INDEX...], got {item!r}") from None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--actions", required=True, help="SEED:INDEX[,...] of `ffan sim-sweep --stable`"
    )
    ap.add_argument("--speed", type=float, default=0.3, help="m/s of descent that halves a step")
    ap.add_argument("--band", type=float, default=0.012, help="m above the table it applies in")
    args = ap.parse_args()
    if not (args.speed > 0 and args.band > 0):
        raise SystemExit(f"--speed and --band must be > 0, got {args.speed}, {args.band}")
    for seed, index in _actions(args.actions):
        try:
            state, pick, place, kind, _ = sweep_action(
                index, seed=seed, sim_overrides=STABILITY_OVERRIDES
            )
        except (TypeError, ValueError) as e:
            raise SystemExit(str(e)) from None
        sim = _HalvingSim(ClothConfig(grid=25, **STABILITY_OVERRIDES), args.speed, args.band)
        sim.set_state(state)
        res = sim.pick_and_place(pick, place)
        row = {"seed": seed, "action": index, "kind": kind, "speed": args.speed, "band": args.band}
        row.update(
            lowest_mm=round(sim.lowest * 1000, 2),
            steps=sim.steps,
            halved_steps=sim.halved,
            slipped=res.slipped.tolist(),
        )
        sim.close()
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
