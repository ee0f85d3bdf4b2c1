"""Pictures of goal sets: a grid of goal point clouds seen from above, coloured by height."""

from __future__ import annotations

import numpy as np

from ffan_jax.data.goals import load_goal_set


def show_goal_set(path: str, out: str, max_goals: int = 40, cols: int = 8) -> int:
    """Draw up to max_goals final goals of the set at `path` to `out` (PNG). Returns count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gs = load_goal_set(path)
    goals = gs.final_goals[:max_goals]
    rows = int(np.ceil(len(goals) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2 * cols, 2.15 * rows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.axis("off")
        if k >= len(goals):
            continue
        x = goals[k]
        order = np.argsort(x[:, 2])  # draw upper layers last
        ax.scatter(
            x[order, 0], x[order, 1], c=x[order, 2] * 1000, s=2, cmap="viridis", vmin=0, vmax=20
        )
        ax.set_xlim(-0.22, 0.22)
        ax.set_ylim(-0.22, 0.22)
        ax.set_aspect("equal")
        title = str(gs.names[k])
        if gs.rotation_deg[k] != 0:
            title += f"\n{gs.rotation_deg[k]:+.0f} deg"
        ax.set_title(title, fontsize=6)
    fig.suptitle(f"goal set '{gs.name}': {len(gs.names)} goals, colour = height 0-20 mm")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return len(goals)
