"""Print a training run's validation rows beside its training error: for each logged
validation of STAGE_DIR/metrics.jsonl, the mean training flow error over the `--window` steps
before it, the validation split's error, and the goal-set metrics (a PickNet stage: its loss
and pick accuracies), then the minutes from the stage's first logged row to its last
(docs/models.md's tables).

    python experiments/tools/run_rows.py RUN/flownet [RUN2/flownet ...] [--window 500]
"""

import argparse
import json
import os
import sys

KEYS = (
    ("flow_error_mm", "val"),
    ("aligned_flow_error_mm", "aligned goal set"),
    ("aligned_pick_flow_error_mm", "at its picks"),
    ("multistep_flow_error_mm", "multi-step folded pairs"),
)
PICK_KEYS = (
    ("loss", "loss %.3f"),
    ("pick1_accuracy", "pick 1 %.1f%%"),
    ("pick2_accuracy", "pick 2 %.1f%%"),
)


def rows(stage_dir: str, window: int) -> list[str]:
    path = os.path.join(stage_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: pass a run's stage directory")
    with open(path) as f:
        log = [json.loads(line) for line in f if line.strip().startswith("{")]
    train = [r for r in log if r.get("kind") == "train" and "flow_error_mm" in r]
    out = []
    for v in (r for r in log if r.get("kind") == "val"):
        s = v["step"]
        w = [r["flow_error_mm"] for r in train if s - window < r["step"] <= s]
        cells = [f"step {s}", "train %.2f" % (sum(w) / len(w)) if w else "train -"]
        cells += [f"{label} {v[k]:.2f}" for k, label in KEYS if k in v]
        if "pick1_accuracy" in v:  # a PickNet stage
            cells = [f"step {s}"] + [
                fmt % (v[k] * (100 if "accuracy" in k else 1)) for k, fmt in PICK_KEYS if k in v
            ]
        out.append(" | ".join(cells))
    times = [r["time"] for r in log if "time" in r]
    if times:
        out.append("first to last row: %.1f min" % ((max(times) - min(times)) / 60))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stage_dirs", nargs="+")
    ap.add_argument("--window", type=int, default=500, help="training steps averaged (500)")
    args = ap.parse_args(argv)
    try:
        for d in args.stage_dirs:
            print(d)
            for line in rows(d, args.window):
                print("  " + line)
    except (FileNotFoundError, KeyError, json.JSONDecodeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
