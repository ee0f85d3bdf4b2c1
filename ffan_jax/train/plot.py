"""`ffan plot-train RUN_DIR`: loss and validation curves from metrics.jsonl to PNG."""

from __future__ import annotations

import json
import os

from ffan_jax.errors import InputError, MissingFileError


def _curve_rows(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise MissingFileError(f"no metrics.jsonl in {run_dir}")
    rows = [json.loads(line) for line in open(path) if line.strip()]
    rows = [r for r in rows if r.get("kind") in ("train", "val")]  # "data" rows are not curves
    if not rows:
        raise InputError(f"{path} is empty")
    return rows


def compare_runs(run_dirs: list[str], out: str, key: str = "flow_error_mm") -> str:
    """One plot of each stage directory's validation `key` against step (an A/B picture)."""
    curves = []
    for d in run_dirs:
        pts = [(r["step"], r[key]) for r in _curve_rows(d) if r["kind"] == "val" and key in r]
        if not pts:
            raise InputError(f"{d}: no validation rows with {key!r}")
        curves.append((d, pts))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for d, pts in curves:
        ax.plot(*zip(*pts, strict=True), "o-", label=d, markersize=3)
    ax.set_xlabel("step")
    ax.set_ylabel(f"validation {key}")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_run(run_dir: str, out: str | None = None) -> str:
    rows = _curve_rows(run_dir)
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


def plot_train(run_dirs: list[str], compare: str | None = None, out: str | None = None) -> list:
    """`ffan plot-train`: with `compare`, one plot of each stage directory's validation
    `compare` key at `out`; else RUN/curves.png and RUN/STAGE/curves.png of one run."""
    from ffan_jax.checkpoints import STAGES

    if compare:
        if not out:
            raise InputError("--compare needs --out PNG")
        return [compare_runs(run_dirs, out, compare)]
    if len(run_dirs) > 1:
        raise InputError("several run directories need --compare KEY")
    run_dir = run_dirs[0]
    outs = [
        plot_run(d)
        for d in [run_dir, *(os.path.join(run_dir, s) for s in STAGES)]
        if os.path.exists(os.path.join(d, "metrics.jsonl"))
    ]
    if not outs:
        raise MissingFileError(f"no metrics.jsonl under {run_dir}")
    return outs
