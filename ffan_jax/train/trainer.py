"""The training loop: one stage of a run trained to its step count, resumable exactly.

`train_stage(cfg, run_dir, stage)` builds the stage's model (`ffan_jax.checkpoints.STAGES`) and
its steps (`ffan_jax.train.stages.STEPS`), then loops over the training split, logging to
RUN/metrics.jsonl, validating, and writing orbax checkpoints (`ffan_jax.checkpoints`).

Per-step randomness is `fold_in(run_key, step)`, and the data order of epoch e is `seed + e`. A
run stopped anywhere and resumed therefore replays exactly the batches and keys of an
uninterrupted run and ends with the same parameters.
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax
import numpy as np
import optax
from flax import nnx

import ffan_jax.train.camera  # noqa: F401  (registers the camera_flownet stage's steps)
import ffan_jax.train.steps  # noqa: F401  (registers FFAN's stages' steps)
from ffan_jax.checkpoints import (
    build_stage,
    load_trained,
    manager,
    params_only,
    restore_state,
    save_state,
    stage_info,
)
from ffan_jax.data.loader import batch_graph, load_split
from ffan_jax.errors import DivergedError, InputError
from ffan_jax.sim.folds import flat_cloth
from ffan_jax.train.batches import (
    device_arrays,
    graph_arrays,
    host_arrays,
    optional_split,
    placeholder_split,
    procedural_fraction,
    procedural_only,
)
from ffan_jax.train.goal_eval import goal_pair_metrics, load_goal_pairs
from ffan_jax.train.parallel import data_mesh, replicate, shard_batch
from ffan_jax.train.runs import check_run_config, init_params
from ffan_jax.train.stages import StageContext, stage_steps

__all__ = ["OPTIMIZER_DEFAULTS", "make_optimizer", "train_stage"]


# The optimizer of every stage: AdamW on a warmup-cosine schedule, gradients clipped by global
# norm. A stage config may change these with its own "optimizer" section.
OPTIMIZER_DEFAULTS = {"clip_norm": 1.0, "weight_decay": 1e-5, "final_lr_factor": 0.05}


def make_optimizer(scfg: dict):
    """The optax optimizer of a stage config: lr, warmup_steps and steps from it, the rest from
    `OPTIMIZER_DEFAULTS` updated by its optional "optimizer" section."""
    opt = {**OPTIMIZER_DEFAULTS, **scfg.get("optimizer", {})}
    unknown = sorted(set(opt) - set(OPTIMIZER_DEFAULTS))
    if unknown:
        raise InputError(f"unknown optimizer fields {unknown}; known: {sorted(OPTIMIZER_DEFAULTS)}")
    sched = optax.warmup_cosine_decay_schedule(
        0.0,
        scfg["lr"],
        scfg["warmup_steps"],
        max(scfg["steps"], scfg["warmup_steps"] + 1),
        end_value=scfg["lr"] * opt["final_lr_factor"],
    )
    return optax.chain(
        optax.clip_by_global_norm(opt["clip_norm"]),
        optax.adamw(sched, weight_decay=opt["weight_decay"]),
    )


# ---------------------------------------------------------------------------- loop
class _Logger:
    """RUN/metrics.jsonl (and TensorBoard when installed). `keep_through`: the step the run
    restarts from, a restored checkpoint's; the rows logged after it by the run that stopped
    (and a line cut short by a kill) are dropped, so that a resumed run's log reads as one
    uninterrupted run. None: a fresh start, which drops every row of an earlier attempt."""

    def __init__(self, run_dir: str, keep_through: int | None = None):
        self.path = os.path.join(run_dir, "metrics.jsonl")
        if jax.process_index() == 0 and os.path.exists(self.path):
            kept = []
            if keep_through is not None:
                with open(self.path) as f:
                    for line in f:
                        try:
                            row = json.loads(line)
                        except json.JSONDecodeError:
                            continue
                        if row.get("step", 0) <= keep_through:
                            kept.append(line if line.endswith("\n") else line + "\n")
            tmp = self.path + ".tmp"
            with open(tmp, "w") as f:
                f.writelines(kept)
            os.replace(tmp, self.path)
        self.tb = None
        if jax.process_index() != 0:  # one log per run, from the first process
            return
        try:  # TensorBoard when installed; the JSONL log is always written
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(os.path.join(run_dir, "tb"))
        except ImportError:
            pass

    def write(self, step: int, kind: str, metrics: dict) -> None:
        if jax.process_index() != 0:  # one log per run, from the first process
            return
        row = {
            "step": step,
            "kind": kind,
            "time": time.time(),
            **{k: float(v) for k, v in metrics.items()},
        }
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self.tb is not None:
            for k, v in metrics.items():
                self.tb.add_scalar(f"{kind}/{k}", float(v), step)


def train_stage(
    cfg: dict,
    run_dir: str,
    stage: str,
    *,
    resume: bool = False,
    flownet_dir: str | None = None,
    init_dir: str | None = None,
    stop_after: int | None = None,
    progress: bool = True,
) -> dict:
    """Train one stage to cfg[stage]["steps"] (or stop early after `stop_after` steps).

    A PickNet stage with flow_input "predicted" needs its trained FlowNet stage at
    `flownet_dir`; a stage with `init` (align_flownet) starts from that trained stage, at
    `init_dir`. A stage whose run directory holds a finished parameters-only checkpoint
    (`reuse_stage`) is not trained again.
    Returns the last validation metrics.
    """
    info, steps = stage_info(stage), stage_steps(stage)
    scfg = cfg[stage]
    if steps.check is not None:
        steps.check(scfg)
    check_run_config(run_dir, cfg, stage, resume)
    if info.is_flownet and procedural_only(scfg):
        # Every sample is drawn in the step: no dataset needed (the validation split is used
        # when it exists).
        grid = int(cfg["data"]["grid"])
        train = placeholder_split(grid, scfg["batch_size"])
        val = optional_split(cfg["data"]["dir"], "val")
        if val is None:
            print(
                f"ffan train: {stage}: no validation split at {cfg['data']['dir']} (`make data` "
                "makes it); it trains on procedural folds alone and its val rows have no "
                "validation-split metrics",
                file=sys.stderr,
            )
    else:
        train = load_split(cfg["data"]["dir"], "train", cfg["data"].get("train_shards"))
        if cfg["data"].get("max_episode_step") is not None:  # the training split only
            train = train.up_to_step(int(cfg["data"]["max_episode_step"]))
        val = load_split(cfg["data"]["dir"], "val")
        grid = train.grid
    bs = scfg["batch_size"]
    graphdef, params = nnx.split(build_stage(stage, cfg))
    tx = make_optimizer(scfg)
    opt_state = tx.init(params)
    mesh = data_mesh(bs)
    # Every cloud shares one mesh, so the graph of one device's share of the batch is fixed.
    local_bs = bs // mesh.size
    step_graph = graph_arrays(
        {"graph": batch_graph(np.zeros((local_bs, train.num_vertices, 3), np.float32), train.edges)}
    )
    # A NumPy constant of the step (not a sharded argument): the start of every procedural fold.
    flat = flat_cloth(grid) if scfg.get("procedural") else None
    flownet = None
    if not info.is_flownet:
        if scfg["flow_input"] == "predicted":
            if flownet_dir is None:
                raise InputError(
                    f"{stage} on predicted flow needs the trained {info.flow_stage} (flownet_dir)"
                )
            flownet, _ = load_trained(flownet_dir, info.flow_stage)
        elif scfg["flow_input"] != "gt":
            raise InputError(f"flow_input must be 'predicted' or 'gt', got {scfg['flow_input']}")
    ctx = StageContext(stage, cfg, graphdef, tx, grid, mesh, flat, flownet)
    step_fn, eval_fn = steps.build(ctx)

    mgr = manager(run_dir)
    step, epoch, batch_pos = 0, 0, 0
    latest = mgr.latest_step() if resume else None
    if latest is not None and params_only(mgr, latest):
        # A finished stage put here by `reuse_stage` (parameters only): nothing to train.
        if latest < scfg["steps"]:
            raise InputError(
                f"{run_dir} holds parameters only (no optimizer state) at step {latest} of "
                f"{scfg['steps']}: it cannot be resumed; use another run directory"
            )
        mgr.close()
        return {"reused_step": latest}
    if latest is not None:
        params, opt_state, pos = restore_state(mgr, latest, params, opt_state)
        step, epoch, batch_pos = pos["step"], pos["epoch"], pos["batch"]
    elif scfg.get("init"):
        params = init_params(scfg["init"], init_dir, stage, cfg, params)
        opt_state = tx.init(params)
    params, opt_state, step_graph = replicate((params, opt_state, step_graph), mesh)
    run_key = jax.random.PRNGKey(cfg["seed"])
    log = _Logger(run_dir, keep_through=None if latest is None else step)
    total = scfg["steps"] if stop_after is None else min(scfg["steps"], step + stop_after)
    if step < total:  # a resume that finds the stage finished leaves its log as it was
        # What this run trained on: a run started on a partly generated dataset says so.
        log.write(
            step,
            "data",
            {
                "train_samples": len(train),
                "val_samples": 0 if val is None else len(val),
                "train_shards": len(train.shards),
            },
        )
    bar = None
    if progress and jax.process_index() == 0:
        from tqdm import tqdm

        bar = tqdm(total=scfg["steps"], initial=step, desc=f"train {stage}", unit="step")
    last_val: dict = {}
    t0, n0 = time.perf_counter(), step
    pairs = None
    if steps.goal_pairs:  # the goal sets' pairs, when they are of this cloth
        pairs = _goal_pairs(cfg["data"].get("goals_dir", "datasets/goals"), grid)
        fwd = jax.jit(lambda p, g, o, gl: nnx.merge(graphdef, p)(g, o, gl))

    def validate():
        rows = []
        for i, vb in enumerate(
            [] if val is None else val.batches(bs, shuffle=False, drop_last=False)
        ):
            vk = jax.random.fold_in(jax.random.PRNGKey(cfg["seed"] + 1), i)
            rows.append(
                (
                    float(vb["mask"].sum()),
                    {
                        k: float(v)
                        for k, v in eval_fn(params, graph_arrays(vb), device_arrays(vb), vk).items()
                    },
                )
            )
        w = sum(r[0] for r in rows)
        out = {k: sum(r[0] * r[1][k] for r in rows) / w for k in rows[0][1]} if rows else {}
        if pairs is not None:
            out.update(
                goal_pair_metrics(lambda g, o, gl: fwd(params, g, o, gl), pairs, train.edges)
            )
        return out

    while step < total:
        for batch in train.batches(bs, shuffle=True, seed=cfg["seed"] + epoch, start=batch_pos):
            key = jax.random.fold_in(run_key, step)
            host = host_arrays(batch)
            if flat is not None:  # which samples are procedural: a function of the step alone
                frac = procedural_fraction(scfg, step)
                u = np.random.default_rng([cfg["seed"], step]).random(bs)
                host["procedural"] = (u < frac).astype(np.float32)
            params, opt_state, metrics = step_fn(
                params, opt_state, step_graph, shard_batch(host, mesh), key
            )
            step += 1
            batch_pos += 1
            if step % scfg["log_every"] == 0 or step == total:
                m = {k: float(v) for k, v in metrics.items()}
                if not np.isfinite(m["loss"]):
                    raise DivergedError(f"{stage} loss became {m['loss']} at step {step}")
                rate = (step - n0) * bs / (time.perf_counter() - t0)
                log.write(step, "train", {**m, "samples_per_second": rate})
                if bar is not None:
                    bar.set_postfix(loss=f"{m['loss']:.4g}", samples_s=f"{rate:.1f}")
            if step % scfg["eval_every"] == 0 or step == scfg["steps"]:
                last_val = validate()
                log.write(step, "val", last_val)
            if step % scfg["ckpt_every"] == 0 or step == total:
                save_state(
                    mgr, step, params, opt_state, {"step": step, "epoch": epoch, "batch": batch_pos}
                )
            if bar is not None:
                bar.update(1)
            if step >= total:
                break
        else:
            epoch += 1
            batch_pos = 0
    if bar is not None:
        bar.close()
    mgr.close()
    return last_val


def _goal_pairs(goals_dir: str, grid: int):
    """The committed goal sets' pairs for validation, or None when they are missing or of
    another cloth size (the tests' 10 x 10 config)."""
    if not os.path.exists(os.path.join(goals_dir, "hard.npz")):
        return None
    pairs = load_goal_pairs(goals_dir)
    return pairs if pairs.grid == grid else None
