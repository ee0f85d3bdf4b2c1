"""Pictures of the simulator: a fold before, mid-air and after."""

from __future__ import annotations

import os

import numpy as np

from ffan_jax.errors import InputError
from ffan_jax.sim.cloth import ClothConfig, ClothSim
from ffan_jax.sim.folds import diagonal_fold_action, half_fold_action

FOLDS = {"half": half_fold_action, "diagonal": diagonal_fold_action}


def render_fold(
    out: str, fold: str = "half", cfg: ClothConfig | None = None, size: int = 400
) -> dict:
    """Run one scripted fold and save a 3-panel PNG (before, mid-air, after). Returns a summary."""
    if fold not in FOLDS:
        raise InputError(f"unknown fold {fold!r}; choose from {sorted(FOLDS)}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = cfg or ClothConfig()
    sim = ClothSim(cfg)
    pick, place = FOLDS[fold](cfg.grid)
    frames = {"before": sim.render_view(size)}

    def grab(phase, i, n):
        if phase == "carry" and i == n // 2:
            frames["mid-air"] = sim.render_view(size)

    res = sim.pick_and_place(pick, place, on_step=grab)
    frames["after"] = sim.render_view(size)
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.3))
    for ax, (name, img) in zip(axes, frames.items(), strict=True):
        ax.imshow(img)
        ax.set_title(name)
        ax.axis("off")
    fig.suptitle(
        f"{fold} fold, {cfg.grid} x {cfg.grid} cloth, {res.steps} steps, settled={res.settled}"
    )
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    sim.close()
    return {
        "out": out,
        "steps": res.steps,
        "settled": res.settled,
        "grasped": np.asarray(res.grasped).tolist(),
    }
