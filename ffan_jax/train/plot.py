"""`ffan plot-train RUN_DIR`: loss and validation curves from metrics.jsonl to PNG."""

from __future__ import annotations

import json
import os


def plot_run(run_dir: str, out: str | None = None) -> str:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no metrics.jsonl in {run_dir}")
    rows = [json.loads(line) for line in open(path) if line.strip()]
    rows = [r for r in rows if r.get("kind") in ("train", "val")]  # "data" rows are not curves
    if not rows:
        raise ValueError(f"{path} is empty")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted(
        {k for r in rows for k in r if k not in ("step", "kind", "time", "samples_per_second")}
    )
    fig, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 3.6), squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        for kind, style in (("train", "-"), ("val", "o-")):
            pts = [(r["step"], r[key]) for r in rows if r["kind"] == kind and key in r]
            if pts:
                ax.plot(*zip(*pts, strict=True), style, label=kind, markersize=3)
        ax.set_xlabel("step")
        ax.set_title(key)
        if key in ("loss",):
            ax.set_yscale("log")
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle(run_dir)
    fig.tight_layout()
    out = out or os.path.join(run_dir, "curves.png")
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
