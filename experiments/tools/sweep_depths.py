"""How deep a saved stability sweep's completed actions went below the table at any physics
step (`ffan_jax.data.stability.depth_counts`), with its divergences and the actions of each kind
whose grasp slipped, for sweeps saved before the summary had these counts, and every action
deeper than 3 mm as [index, kind, mm, arms that slipped], so that two sweeps of one seed under
other settings can be compared action by action.

Usage: python experiments/tools/sweep_depths.py results/stability.json [MORE.json ...]
"""

import json
import sys

from ffan_jax.data.stability import DEPTH_LIMIT, depth_counts, slipped_by_kind


def main(paths) -> int:
    if not paths:
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        return 2
    for path in paths:
        try:
            with open(path) as f:
                res = json.load(f)
            rows = res["rows"]
            out = {
                "file": path,
                "actions": len(rows),
                "sim_overrides": res.get("sim_overrides", {}),
                "diverged": res.get("diverged"),
                "diverged_at": [i for i, r in enumerate(rows) if r["status"] == "diverged"],
                **depth_counts(rows),
                "slipped_by_kind": slipped_by_kind(rows),
                "below_3mm_actions": [
                    [i, r["kind"], round(r["min_z_during"] * 1000, 2), r.get("slipped", 0)]
                    for i, r in enumerate(rows)
                    if r["min_z_during"] < -DEPTH_LIMIT  # NaN (not completed) is not below
                ],
            }
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"error: {path}: not a saved sweep ({e!r})", file=sys.stderr)
            return 1
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
