"""Validation flow error of a trained 3DFlowNet against the number K of Alg. 1 iterations.

For K = 1..: the unweighted flow error (mm) on the validation split, with aligned goals and with
goals rotated by +-180 deg (the training augmentation's rotation, no aligned fraction), next to
the zero-flow baseline on the same targets. This is the paper's Fig. 6, and how the bundled
checkpoint's K is chosen.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ffan_jax.data.loader import load_split
from ffan_jax.policy import iterative_flow
from ffan_jax.train.losses import flow_error_mm
from ffan_jax.train.trainer import _augment, _graph_arrays, _jaxify, load_trained

__all__ = ["choose_iterations", "validation_flow_error"]


def validation_flow_error(run_dir: str, ks: list[int], batch_size: int = 8) -> list[dict]:
    """One row per (rotated, K): flow_error_mm, zero_flow_baseline_mm, samples."""
    model, cfg = load_trained(run_dir, "flownet")
    val = load_split(cfg["data"]["dir"], "val")
    rows = []
    for rotate in (False, True):
        aug = dict(cfg["flownet"]["augment"], rotate=rotate, aligned_fraction=0.0)
        for k in ks:

            @jax.jit
            def predict(g, o, gl, k=k):
                return iterative_flow(lambda a, b: model(g, a, b), o, gl, k)

            err = zero = weight = 0.0
            for i, vb in enumerate(val.batches(batch_size, shuffle=False, drop_last=False)):
                key = jax.random.fold_in(jax.random.PRNGKey(cfg["seed"] + 1), i)
                jb = _jaxify(vb)
                keys = jax.random.split(key, jb["obs"].shape[0])
                goal, flow = _augment(jb, keys, val.grid, aug)
                pred = predict(_graph_arrays(vb), jb["obs"], goal)
                w = float(vb["mask"].sum())
                weight += w
                err += w * float(flow_error_mm(pred, flow, jb["mask"]))
                zero += w * float(flow_error_mm(jnp.zeros_like(flow), flow, jb["mask"]))
            rows.append(
                {
                    "val_goals_rotated": rotate,
                    "iterations": k,
                    "flow_error_mm": err / weight,
                    "zero_flow_baseline_mm": zero / weight,
                    "samples": int(weight),
                }
            )
    return rows


def choose_iterations(rows: list[dict]) -> dict:
    """The policy settings for a checkpoint from `validation_flow_error` rows: the K with the
    lowest mean validation flow error over aligned and rotated goals (the policy runs both: the
    first pass on the rotated pair, the second on the aligned one), as the paper chose K = 3.

    Returns the contents of a bundle's policy.json: {"iterations": K, "_why": ..., "_validation":
    rows}; keys with a leading underscore are notes that the policy loader skips."""
    ks = sorted({r["iterations"] for r in rows})
    if not ks:
        raise ValueError("no validation rows to choose K from")
    err = {
        k: [r["flow_error_mm"] for r in rows if r["iterations"] == k and r["samples"] > 0]
        for k in ks
    }
    if any(len(v) != 2 for v in err.values()):
        raise ValueError("need one aligned and one rotated validation row for every K")
    mean = {k: sum(v) / 2 for k, v in err.items()}
    best = min(ks, key=lambda k: (mean[k], k))
    table = ", ".join(f"K = {k}: {mean[k]:.1f} mm" for k in ks)
    return {
        "iterations": best,
        "_why": (
            "K chosen on the validation flow error (mean of aligned and rotated +-180 deg goals), "
            f"as the paper chose K = 3: {table}"
        ),
        "_validation": rows,
    }
