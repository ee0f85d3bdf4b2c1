"""`ffan eval`: several methods on several goal sets, each written to OUT/SET-METHOD/."""

from __future__ import annotations

import os
import sys

from tqdm import tqdm

from ffan_jax.checkpoints import METHODS
from ffan_jax.data.goals import GOAL_SETS, load_goal_set
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.eval.closed_loop import evaluate
from ffan_jax.eval.report import write_results

__all__ = ["evaluate_sets", "parse_names"]


def parse_names(text: str, known, what: str) -> list[str]:
    """'a,b' (or 'all') -> the names, each of `known`; a clear error for any other."""
    names = list(known) if text == "all" else text.split(",")
    for n in names:
        if n not in known:
            raise InputError(f"unknown {what} {n!r}; choose from {list(known)} or all")
    return names


def evaluate_sets(
    sets: str,
    methods: str,
    ckpts: dict[str, str],
    out: str,
    *,
    goals_dir: str = "datasets/goals",
    workers: int | None = None,
    limit: int | None = None,
    seed: int = 0,
    policy_overrides: dict | None = None,
    shard_index: int = 0,
    num_shards: int = 1,
    goal_camera: dict | None = None,
) -> list[dict]:
    """Evaluate each method of `methods` on each goal set of `sets` (comma lists, or "all"),
    with a progress bar per pair, and write each to OUT/SET-METHOD/ (OUT/SET-METHOD/shard-I-of-N
    when sharded; `ffan eval-merge` joins them). ckpts: {method: checkpoint directory}, with
    "default" for methods not named. goal_camera: as for `evaluate` (camera input). Returns
    the summaries."""
    set_names = parse_names(sets, GOAL_SETS, "goal set")
    method_names = parse_names(methods, METHODS, "method")
    ckpt = {m: ckpts.get(m, ckpts.get("default")) for m in method_names}
    for c in set(ckpt.values()):
        if c is None or not os.path.isdir(c):
            raise MissingFileError(f"checkpoint directory {c} not found")
    summaries = []
    for s in set_names:
        gs = load_goal_set(os.path.join(goals_dir, f"{s}.npz"))
        g = len(gs.names) if limit is None else min(limit, len(gs.names))
        total = int(gs.num_steps[:g].sum())
        for m in method_names:
            with tqdm(total=total, desc=f"eval {s} {m}", unit="action", file=sys.stderr) as bar:
                res = evaluate(
                    s,
                    ckpt[m],
                    m,
                    goals_dir=goals_dir,
                    workers=workers,
                    limit=limit,
                    seed=seed,
                    progress=bar.update,
                    policy_overrides=policy_overrides,
                    shard_index=shard_index,
                    num_shards=num_shards,
                    goal_camera=goal_camera,
                )
            path = os.path.join(out, f"{s}-{m}")
            if num_shards > 1:
                path = os.path.join(path, f"shard-{shard_index}-of-{num_shards}")
            paths = write_results(res, path)
            summaries.append(res.summary)
            tqdm.write(f"wrote {paths['csv']}, {paths['summary']}, {paths['figure']}", sys.stderr)
    return summaries
