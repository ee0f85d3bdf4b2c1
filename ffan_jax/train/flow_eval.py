"""Validation flow error of a trained 3DFlowNet against the number K of Alg. 1 iterations.

For K = 1..: the unweighted flow error (mm) on the validation split, with aligned goals and with
goals rotated by +-180 deg (the training augmentation's rotation, no aligned fraction), next to
the zero-flow baseline on the same targets. This is the paper's Fig. 6, and how the bundled
checkpoint's K is chosen; and, for each `PolicyConfig.flow_average` asked for, the same with the
flow averaged over the cloth mesh's symmetries, which the bundle chooses along with K.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from ffan_jax.checkpoints import load_trained
from ffan_jax.data.cache import locate_data_dir
from ffan_jax.data.loader import batch_graph, load_split
from ffan_jax.errors import InputError
from ffan_jax.policy import FLOW_AVERAGES, flow_averaged, iterative_flow
from ffan_jax.train.batches import augment_goals, device_arrays, graph_arrays
from ffan_jax.train.losses import flow_error_mm

__all__ = [
    "ALIGNMENT_CANDIDATES",
    "ALIGNMENT_SOURCES",
    "choose_alignment",
    "choose_iterations",
    "validation_alignment",
    "validation_flow_error",
]


def validation_flow_error(
    run_dir: str, ks: list[int], batch_size: int = 8, averages=("none",)
) -> list[dict]:
    """One row per (rotated, flow average, K): flow_error_mm, zero_flow_baseline_mm, samples;
    rows of a flow average other than "none" also name it (`flow_average`). `averages`: keys
    of `FLOW_AVERAGES`, each pass of Alg. 1 averaged over its maps."""
    bad = [a for a in averages if a not in FLOW_AVERAGES]
    if bad or not averages:
        raise InputError(f"unknown flow averages {bad}; choose from {tuple(FLOW_AVERAGES)}")
    model, cfg = load_trained(run_dir, "flownet")
    val = load_split(locate_data_dir(cfg["data"]["dir"]), "val")
    rows = []
    combos = [(avg, k) for avg in averages for k in ks]
    bar = tqdm(total=2 * len(combos), desc="validation flow error", unit="K", file=sys.stderr)
    for rotate in (False, True):
        aug = dict(cfg["flownet"]["augment"], rotate=rotate, aligned_fraction=0.0)
        for avg, k in combos:
            maps = FLOW_AVERAGES[avg]

            @jax.jit
            def predict(g, o, gl, k=k, maps=maps):
                def fn(a, b):
                    return flow_averaged(lambda x, y: model(g, x, y), a, b, maps)

                return iterative_flow(fn, o, gl, k)

            err = zero = weight = 0.0
            for i, vb in enumerate(val.batches(batch_size, shuffle=False, drop_last=False)):
                key = jax.random.fold_in(jax.random.PRNGKey(cfg["seed"] + 1), i)
                jb = device_arrays(vb)
                keys = jax.random.split(key, jb["obs"].shape[0])
                goal, flow = augment_goals(jb, keys, val.grid, aug)
                pred = predict(graph_arrays(vb), jb["obs"], goal)
                w = float(vb["mask"].sum())
                weight += w
                err += w * float(flow_error_mm(pred, flow, jb["mask"]))
                zero += w * float(flow_error_mm(jnp.zeros_like(flow), flow, jb["mask"]))
            row = {
                "val_goals_rotated": rotate,
                "iterations": k,
                "flow_error_mm": err / weight,
                "zero_flow_baseline_mm": zero / weight,
                "samples": int(weight),
            }
            rows.append(row if avg == "none" else {**row, "flow_average": avg})
            bar.update(1)
    bar.close()
    return rows


def choose_iterations(rows: list[dict], aligned_only: bool = False) -> dict:
    """The policy settings for a checkpoint from `validation_flow_error` rows: the K (and flow
    average, where rows of several were measured) with the lowest mean validation flow error
    over aligned and rotated goals (the policy runs both: the first pass on the rotated pair,
    the second on the aligned one), as the paper chose K = 3. `aligned_only` (a FlowNet trained
    on aligned goals, whose rotated pairs the policy never gives it: the search's candidates
    and the second pass are near-aligned): the aligned error alone. Ties go to the fewer
    FlowNet passes (K times the flow average's maps).

    Returns the contents of a bundle's policy.json: {"iterations": K, ["flow_average": A,]
    "_why": ..., "_validation": rows}; keys with a leading underscore are notes that the policy
    loader skips. flow_average is written only when it is not "none"."""
    combos = sorted(
        {(r.get("flow_average", "none"), r["iterations"]) for r in rows},
        key=lambda c: (list(FLOW_AVERAGES).index(c[0]), c[1]),
    )
    if not combos:
        raise InputError("no validation rows to choose K from")
    err = {
        c: [
            r["flow_error_mm"]
            for r in rows
            if (r.get("flow_average", "none"), r["iterations"]) == c
            and r["samples"] > 0
            and not (aligned_only and r["val_goals_rotated"])
        ]
        for c in combos
    }
    want = 1 if aligned_only else 2
    if any(len(v) != want for v in err.values()):
        raise InputError("need one aligned and one rotated validation row for every K")
    mean = {c: sum(v) / want for c, v in err.items()}
    best = min(combos, key=lambda c: (mean[c], c[1] * len(FLOW_AVERAGES[c[0]])))

    def name(c):
        return f"K = {c[1]}" + ("" if c[0] == "none" else f", flow averaged ({c[0]})")

    table = ", ".join(f"{name(c)}: {mean[c]:.2f} mm" for c in combos)
    goals = "aligned goals" if aligned_only else "mean of aligned and rotated +-180 deg goals"
    what = "K" if len({c[0] for c in combos}) == 1 else "K and flow average"
    out = {"iterations": best[1]}
    if best[0] != "none":
        out["flow_average"] = best[0]
    return {
        **out,
        "_why": f"{what} chosen on the validation flow error ({goals}), as the paper chose "
        "K = 3: " + table,
        "_validation": rows,
    }


# Where `validation_alignment` turns its goals: the run's validation split, or procedural folds.
ALIGNMENT_SOURCES = ("val", "procedural")
PROCEDURAL_ALIGNMENT_SAMPLES = 152  # twice the default validation split's 76 samples


class _Pairs:
    """Procedural (obs, goal) pairs in the `FoldDataset.batches` layout that
    `validation_alignment` reads (obs, goal, pick_vertex, mask; no pick: -1)."""

    def __init__(self, obs, goal, edges, grid):
        self.obs, self.goal, self.edges, self.grid = obs, goal, edges, grid

    def __len__(self):
        return len(self.obs)

    def batches(self, batch_size, shuffle=False, drop_last=False):
        for i in range(0, len(self.obs), batch_size):
            obs, goal = self.obs[i : i + batch_size], self.goal[i : i + batch_size]
            b = len(obs)
            if b < batch_size:  # padded to one shape, the padding masked out
                pad = batch_size - b
                obs = np.concatenate([obs, np.repeat(obs[-1:], pad, 0)])
                goal = np.concatenate([goal, np.repeat(goal[-1:], pad, 0)])
            mask = (np.arange(batch_size) < b).astype(np.float32)
            pv = np.full((batch_size, 2), -1, np.int32)
            yield {"obs": obs, "goal": goal, "pick_vertex": pv, "mask": mask}


def _procedural_split(cfg: dict, val, samples: int, batch_size: int) -> _Pairs:
    """`samples` procedural pairs from the FlowNet stage's generator config (the default
    ProceduralConfig when it trained on none), from a key of the run's seed that training
    never draws (its steps fold the step number into seed-derived keys)."""
    from ffan_jax.data.procedural import procedural_config, procedural_samples
    from ffan_jax.sim.folds import flat_cloth

    pcfg = procedural_config((cfg["flownet"].get("procedural") or {}).get("generator"))
    flat = flat_cloth(val.grid)
    keys = jax.random.split(jax.random.PRNGKey(cfg["seed"] + 7919), samples)
    obs, goal = jax.jit(procedural_samples, static_argnums=(2, 3))(keys, flat, val.grid, pcfg)
    return _Pairs(np.asarray(obs), np.asarray(goal), val.edges, val.grid)


# The estimated alignments `choose_alignment` compares, cheapest first (ties go to the first).
ALIGNMENT_CANDIDATES = (
    {"first_pass": "flow", "shape_rounds": 0},
    {"first_pass": "flow", "shape_rounds": 2},
    {"first_pass": "search", "shape_rounds": 0},
    {"first_pass": "search", "shape_rounds": 2},
    {"first_pass": "search", "shape_rounds": 2, "search_top": 4},
    {"first_pass": "search", "shape_rounds": 2, "search_place": "box"},
    {"first_pass": "search", "shape_rounds": 2, "search_place": "edges"},
    # The shape rounds on the part of the cloth the fold leaves in place (1 cm: under a mesh
    # cell of predicted motion).
    {"first_pass": "search", "shape_rounds": 2, "search_place": "edges", "shape_static": 0.01},
    # Ranked by the Chamfer distance of each candidate's predicted shape to the candidate, not by
    # RANSAC's inliers (docs/alignment.md, "Ranking by the predicted shape's Chamfer distance").
    {
        "first_pass": "search",
        "shape_rounds": 2,
        "search_place": "edges",
        "shape_static": 0.01,
        "search_score": "shape-chamfer",
    },
)


def validation_alignment(
    run_dir: str,
    iterations: int,
    candidates=None,
    batch_size: int = 8,
    max_samples: int | None = None,
    align_dir: str | None = None,
    max_episode_step: int | None = None,
    flow_average: str = "none",
    source: str = "val",
    samples: int = PROCEDURAL_ALIGNMENT_SAMPLES,
) -> list[dict]:
    """The policy's estimated alignment (`estimate_alignment`) on held-out pairs, each goal
    turned by a uniform angle in [-180, 180) deg about its centroid and moved up to 2 cm: one
    row per candidate policy setting with the share of goals whose recovered angle is within
    2 deg of the true one modulo 90 deg (the square cloth's symmetry) and the median error.
    `candidates` defaults to ALIGNMENT_CANDIDATES (looked up at call time). `align_dir`: the
    run's align_flownet stage, which then runs the first pass (as the policy does with a
    bundle that has one). `max_episode_step`: only the samples up to that step of each
    episode (0: the folds from flat). `flow_average`: `PolicyConfig.flow_average` for every
    candidate (the shape rounds' flow; rows name it when it is not "none").

    `source`: "val", the run's validation split (its random-action episodes), or
    "procedural", `samples` procedural folds (`ffan_jax.data.procedural`, the FlowNet stage's
    own generator config, drawn from a fixed key that no training step uses: held-out folds
    from flat and of folded cloths, like the goal sets' single and multi-step goals)."""
    from ffan_jax.align.ransac import RansacConfig
    from ffan_jax.data.loader import augment_goal
    from ffan_jax.geometry import fit_rigid
    from ffan_jax.policy import PolicyConfig, estimate_alignment
    from ffan_jax.train.goal_eval import angle_error_deg

    if source not in ALIGNMENT_SOURCES:
        raise InputError(f"unknown alignment source {source!r}; known: {ALIGNMENT_SOURCES}")
    if source == "procedural" and max_episode_step is not None:
        raise InputError("max_episode_step selects validation samples: not with procedural folds")
    if not (isinstance(samples, int) and samples >= 1):
        raise InputError(f"samples must be an int >= 1, got {samples!r}")
    candidates = ALIGNMENT_CANDIDATES if candidates is None else candidates
    model, cfg = load_trained(run_dir, "flownet")
    first = load_trained(align_dir, "align_flownet")[0] if align_dir else None
    val = load_split(locate_data_dir(cfg["data"]["dir"]), "val")
    if max_episode_step is not None:
        val = val.up_to_step(max_episode_step)
    if source == "procedural":
        val = _procedural_split(cfg, val, samples, batch_size)
    n = len(val) if max_samples is None else min(max_samples, len(val))
    rows = []
    for cand in tqdm(candidates, desc="alignment settings", unit="setting", file=sys.stderr):
        pcfg = PolicyConfig(
            iterations=iterations,
            ransac=RansacConfig(in_plane=True),
            flow_average=flow_average,
            **cand,
        )

        @jax.jit
        def align(g, obs, goal, keys, pcfg=pcfg):
            def one(o, gl, k):
                first_fn = None if first is None else (lambda a, b: first(g, a[None], b[None])[0])
                return estimate_alignment(
                    lambda a, b: model(g, a[None], b[None])[0], o, gl, k, pcfg, first_fn
                ).rotation

            return jax.vmap(one)(obs, goal, keys)

        errs = []
        for i, vb in enumerate(val.batches(batch_size, shuffle=False, drop_last=False)):
            key = jax.random.fold_in(jax.random.PRNGKey(cfg["seed"] + 2), i)
            jb = device_arrays(vb)
            keys = jax.random.split(key, jb["obs"].shape[0])
            turned, _, _ = jax.vmap(
                lambda k, o, gl, pv: augment_goal(
                    k, o, gl, pv, val.grid, 180.0, 0.02, relabel=False
                )
            )(keys, jb["obs"], jb["goal"], jb["pick_vertex"])
            # The true angle, from the goal and its turned copy (index-matched by construction).
            true = jax.vmap(lambda a, b: fit_rigid(a, b, in_plane=True)[0])(jb["goal"], turned)
            true_deg = np.degrees(np.arctan2(np.asarray(true[:, 1, 0]), np.asarray(true[:, 0, 0])))
            g1 = graph_arrays({"graph": batch_graph(np.asarray(vb["obs"][:1]), val.edges)})
            # RANSAC's keys: independent of the augmentation's.
            rkeys = jax.random.split(jax.random.fold_in(key, 1), len(keys))
            rot = np.asarray(align(g1, jb["obs"], turned, rkeys))
            err = np.abs(angle_error_deg(rot, true_deg))
            errs.extend(err[np.asarray(vb["mask"]) > 0].tolist())
            if len(errs) >= n:
                break
        errs = np.asarray(errs[:n])
        rows.append(
            {
                **cand,
                **({} if flow_average == "none" else {"flow_average": flow_average}),
                **({} if source == "val" else {"source": source}),
                "iterations": iterations,
                "within2_pct": float(100.0 * np.mean(errs <= 2.0)),
                "median_deg": float(np.median(errs)),
                "samples": int(len(errs)),
            }
        )
    return rows


def _setting(row: dict) -> str:
    text = f"{row['first_pass']} + {row['shape_rounds']} shape rounds"
    if row.get("search_place", "centroid") != "centroid":
        text += f", {row['search_place']} placement"
    if row.get("search_score", "inliers") != "inliers":
        text += f", ranked by {row['search_score']}"
    if row.get("shape_static", 0.0) > 0.0:
        text += f", static part (under {100 * row['shape_static']:g} cm)"
    if row.get("shape_guard", False):
        text += ", guarded"
    return text + (f", top {row['search_top']}" if row.get("search_top", 1) > 1 else "")


def choose_alignment(rows: list[dict]) -> dict:
    """The policy's alignment settings from `validation_alignment` rows: the most goals within
    2 deg, then the lowest median (ties to the first, cheaper, candidate)."""
    if not rows:
        raise InputError("no validation rows to choose the alignment from")
    best = min(range(len(rows)), key=lambda i: (-rows[i]["within2_pct"], rows[i]["median_deg"], i))
    r = rows[best]
    where = "procedural folds" if r.get("source") == "procedural" else "the validation split"
    table = "; ".join(
        f"{_setting(x)}: {x['within2_pct']:.1f}% within 2 deg, median {x['median_deg']:.2f} deg"
        for x in rows
    )
    keys = (
        "first_pass",
        "shape_rounds",
        "search_top",
        "search_place",
        "search_score",
        "shape_static",
        "shape_guard",
    )
    chosen = {k: r[k] for k in r if k in keys}
    return {
        **chosen,
        "_why_alignment": (
            f"alignment chosen on {where} with goals turned by +-180 deg "
            f"({r['samples']} samples): {table}"
        ),
        "_validation_alignment": rows,
    }
