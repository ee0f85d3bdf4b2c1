"""Validation curves of training runs side by side (a controlled A/B: one config field
different), from each run's `STAGE/metrics.jsonl`.

Usage: python experiments/tools/plot_ab.py --stage picknet --metrics loss,pick1_accuracy \
           --out docs/figures/ab.png LABEL=RUN_DIR [LABEL=RUN_DIR ...]
"""

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def val_rows(run_dir: str, stage: str) -> list[dict]:
    path = os.path.join(run_dir, stage, "metrics.jsonl")
    if not os.path.isfile(path):
        raise SystemExit(f"no {stage} metrics at {path} (is {run_dir} a run directory?)")
    rows = []
    with open(path) as f:
        for line in f:
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by a kill
            if r.get("kind") == "val":
                rows.append(r)
    if not rows:
        raise SystemExit(f"{path} has no validation rows")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    ap.add_argument("--stage", default="picknet")
    ap.add_argument("--metrics", default="loss")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    metrics = args.metrics.split(",")
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
    for spec in args.runs:
        label, _, run_dir = spec.partition("=")
        if not run_dir:
            raise SystemExit(f"expected LABEL=RUN_DIR, got {spec!r}")
        rows = val_rows(run_dir, args.stage)
        for ax, m in zip(axes[0], metrics, strict=True):
            pts = [(r["step"], r[m]) for r in rows if m in r]
            if not pts:
                known = sorted({k for r in rows for k in r} - {"step", "kind", "time"})
                raise SystemExit(f"{run_dir}: no validation rows with {m!r}; known: {known}")
            ax.plot(*zip(*pts, strict=True), marker="o", label=label)
    # More than four runs: one legend below the panels, where it hides no curve.
    below = len(args.runs) > 4
    for ax, m in zip(axes[0], metrics, strict=True):
        ax.set_xlabel("step")
        ax.set_title(f"{args.stage}: validation {m}")
        ax.grid(alpha=0.3)
        if not below:
            ax.legend()
    if below:
        handles, labels = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8)
        fig.tight_layout(rect=(0, 0.06 * ((len(labels) + 3) // 4) + 0.02, 1, 1))
    else:
        fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
