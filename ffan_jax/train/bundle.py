"""`ffan bundle RUN --out DIR`: copy a trained run's final checkpoints into a small, committable
checkpoint directory (DIR/{flownet,picknet}, and DIR/align_flownet when the run has one, for
FFAN; DIR/{ffn_flownet,ffn_picknet} for the FFN baseline), with each stage's config, metrics
and curves.

Only the latest step of each stage is kept, and only its parameters: the optimizer state (two
thirds of a training checkpoint, under Adam) is left out, so a bundle evaluates but does not
resume training. It loads with `load_trained` like the run, and `ffan eval --ckpt DIR` uses it.

`ffan bundle DIR --out DIR` (a bundle as its own run) copies nothing: it re-chooses DIR's
policy.json on the validation split with the flags given, the parameters and bundle.json kept.

`ffan bundle RUN --out DIR --stages camera_flownet` (`add_stages`) copies only the named stages
into an existing bundle, the rest of it kept: the camera FlowNet, trained in its own run from
the bundle's FlowNet, is added so.
"""

from __future__ import annotations

import json
import os
import shutil

from flax import nnx

from ffan_jax.checkpoints import STAGES, flow_stages, load_trained, manager, save_params
from ffan_jax.errors import InputError, MissingFileError

__all__ = ["add_stages", "bundle_run"]

KEEP = ("config.json", "metrics.jsonl", "curves.png")
KEEP_IDENTITY_WHY = (
    "keep_identity: parameter-free (the goal as given against the fit, by the same Chamfer "
    "distance of the predicted shape), not chosen on validation; switched on by --keep-identity "
    "after its measurements for the bundle of 2026-12-18, on procedural folds and in closed loop "
    "(docs/alignment.md, 'Keeping the goal as given')"
)
IDENTITY_TOLERANCE_WHY = (
    "identity_tolerance: a fit that moves the goal by at most this (m, RMS) is not applied; set "
    "by --identity-tolerance above the ground-truth fit's shift on aligned folds simulated for "
    "it alone (python experiments/tools/alignment_floor.py; docs/alignment.md, 'A fit too small "
    "to apply')"
)
PICKS_WHY = (
    "{fields}: set by --pick-average / --pick-combine, not chosen here; `make bundle` sets "
    "mesh / best after a closed-loop comparison on 40 procedural folds of the flat cloth, goals "
    "in no goal set (python experiments/tools/validation_goals.py --procedural 40; "
    "docs/alignment.md, 'The picks of the surest map')"
)


def bundle_run(
    run_dir: str,
    out_dir: str,
    choose_k: list[int] | None = None,
    choose_alignment_too: bool = False,
    keep_identity: bool = False,
    choose_flow_average: bool = False,
    alignment_source: str = "val",
    alignment_samples: int | None = None,
    identity_tolerance: float | None = None,
    pick_average: str | None = None,
    pick_combine: str | None = None,
) -> dict:
    """Returns {stage: step} of the checkpoints copied.

    choose_k (FFAN runs): also write DIR/policy.json with the K of Alg. 1 among these that gives
    the lowest validation flow error (`choose_iterations`; on aligned goals alone for a FlowNet
    trained on aligned goals), measured on the run's validation split. choose_alignment_too:
    policy.json also gets the estimated alignment (first pass, shape rounds) that recovers the
    most validation goals' rotations (`choose_alignment`). keep_identity (with choose_k):
    policy.json also switches on `PolicyConfig.keep_identity`, the parameter-free check that
    keeps a goal as given when it explains the predicted shape at least as well as the
    alignment (docs/alignment.md). choose_flow_average (with choose_k): K is chosen together
    with `PolicyConfig.flow_average` (each of `FLOW_AVERAGES`) on the same validation error.
    alignment_source (with choose_alignment_too): where the turned goals come from, "val" (the
    run's validation split) or "procedural" (`alignment_samples` held-out procedural folds;
    `validation_alignment`). identity_tolerance (with choose_k, m >= 0): written to policy.json
    as `PolicyConfig.identity_tolerance`, not chosen here. pick_average, pick_combine (with
    choose_k): written to policy.json as those `PolicyConfig` fields, not chosen here.
    run_dir the same directory as out_dir (a bundle): nothing is copied and only policy.json is
    written (needs choose_k).
    """
    if choose_alignment_too and not choose_k:
        raise InputError("choose_alignment_too is chosen at the chosen K, which needs choose_k")
    if keep_identity and not choose_k:
        raise InputError("keep_identity is written to policy.json, which needs choose_k")
    if choose_flow_average and not choose_k:
        raise InputError("choose_flow_average is chosen with K, which needs choose_k")
    if identity_tolerance is not None and not choose_k:
        raise InputError("identity_tolerance is written to policy.json, which needs choose_k")
    if identity_tolerance is not None and not identity_tolerance >= 0.0:
        raise InputError(f"identity_tolerance must be >= 0 (m), got {identity_tolerance}")
    picks = {
        k: v
        for k, v in (("pick_average", pick_average), ("pick_combine", pick_combine))
        if v is not None
    }
    if picks and not choose_k:
        raise InputError(f"{', '.join(picks)} are written to policy.json, which needs choose_k")
    if picks:
        from ffan_jax.policy import PolicyConfig

        PolicyConfig(**picks)  # an unknown value raises here, before anything is measured
    from ffan_jax.train.flow_eval import ALIGNMENT_SOURCES, PROCEDURAL_ALIGNMENT_SAMPLES

    if alignment_source not in ALIGNMENT_SOURCES:
        raise InputError(
            f"unknown alignment source {alignment_source!r}; known: {ALIGNMENT_SOURCES}"
        )
    if (alignment_source != "val" or alignment_samples is not None) and not choose_alignment_too:
        raise InputError("alignment_source and alignment_samples need choose_alignment_too")
    if alignment_samples is not None and not (
        isinstance(alignment_samples, int) and alignment_samples >= 1
    ):
        raise InputError(f"alignment_samples must be an int >= 1, got {alignment_samples!r}")
    if alignment_samples is not None and alignment_source != "procedural":
        raise InputError(
            "alignment_samples counts procedural folds (alignment_source='procedural')"
        )
    in_place = os.path.realpath(run_dir) == os.path.realpath(out_dir)
    if in_place and not choose_k:
        raise InputError(
            f"bundling {run_dir} onto itself only re-chooses policy.json: needs choose_k"
        )
    steps = {}
    pairs = [(f, p) for p, f in flow_stages().items() if os.path.isdir(os.path.join(run_dir, f))]
    if not pairs:
        raise MissingFileError(
            f"no trained run at {run_dir} (needs {' or '.join(flow_stages().values())}/)"
        )
    found = {}  # every stage is checked first
    for stage in (s for pair in pairs for s in pair):
        src = os.path.join(run_dir, stage)
        if not os.path.exists(os.path.join(src, "config.json")):
            raise MissingFileError(f"no trained {stage} stage at {src} (missing config.json)")
        step = manager(src).latest_step()
        if step is None:
            raise MissingFileError(f"no checkpoint under {src}/checkpoints")
        found[stage] = (src, step)
    align = os.path.join(run_dir, "align_flownet")  # FFAN's optional alignment FlowNet
    if "flownet" in found and os.path.isdir(align):
        step = manager(align).latest_step()
        if step is None or not os.path.exists(os.path.join(align, "config.json")):
            raise MissingFileError(f"{align} holds no trained align_flownet stage")
        found["align_flownet"] = (align, step)
    policy = None
    if choose_k:  # measured on the run, before anything in out_dir is replaced
        if "flownet" not in found:
            raise InputError("choosing K needs an FFAN run (flownet/ and picknet/)")
        from ffan_jax.train.flow_eval import (
            choose_alignment,
            choose_iterations,
            validation_alignment,
            validation_flow_error,
        )

        flow_dir = found["flownet"][0]
        with open(os.path.join(flow_dir, "config.json")) as f:
            rotated = json.load(f)["flownet"].get("augment", {}).get("rotate", False)
        from ffan_jax.policy import FLOW_AVERAGES

        averages = tuple(FLOW_AVERAGES) if choose_flow_average else ("none",)
        rows = validation_flow_error(flow_dir, choose_k, averages=averages)
        policy = choose_iterations(rows, aligned_only=not rotated)
        if choose_alignment_too:
            align_dir = found.get("align_flownet", (None,))[0]
            policy.update(
                choose_alignment(
                    validation_alignment(
                        flow_dir,
                        policy["iterations"],
                        align_dir=align_dir,
                        flow_average=policy.get("flow_average", "none"),
                        source=alignment_source,
                        samples=(
                            PROCEDURAL_ALIGNMENT_SAMPLES
                            if alignment_samples is None
                            else alignment_samples
                        ),
                    )
                )
            )
        if keep_identity:
            policy["keep_identity"] = True
            policy["_why_keep_identity"] = KEEP_IDENTITY_WHY
        if identity_tolerance is not None:
            policy["identity_tolerance"] = float(identity_tolerance)
            policy["_why_identity_tolerance"] = IDENTITY_TOLERANCE_WHY
        if picks:
            policy.update(picks)
            fields = ", ".join(f"{k} {v!r}" for k, v in picks.items())
            policy["_why_picks"] = PICKS_WHY.format(fields=fields)
    policy_path = os.path.join(out_dir, "policy.json")
    if in_place:  # a bundle re-chosen: parameters and bundle.json as they are
        _write_json(policy_path, policy)
        return {stage: step for stage, (_, step) in found.items()}
    stale = os.path.join(out_dir, "align_flownet")
    if "flownet" in found and "align_flownet" not in found and os.path.isdir(stale):
        shutil.rmtree(stale)  # the replaced bundle's: it belongs to another FlowNet
    for stage, (src, step) in found.items():
        steps[stage] = _copy_stage(src, out_dir, stage, step)
    with open(os.path.join(out_dir, "bundle.json"), "w") as f:
        json.dump({"run": run_dir, "steps": steps}, f, indent=1, sort_keys=True)
    if policy is not None:
        _write_json(policy_path, policy)
    elif os.path.exists(policy_path):
        os.remove(policy_path)  # it was validated for the checkpoint this bundle replaced
    return steps


def add_stages(run_dir: str, out_dir: str, stages: list[str]) -> dict:
    """Copy the final parameters of `stages` of the run at `run_dir` into the bundle at
    `out_dir`, whose other stages, policy.json and camera_policy.json are kept; bundle.json
    records each one's run and step under "added". An entry "SRC=DEST" bundles the run's stage
    SRC as the bundle's stage DEST (a FlowNet trained further under another stage's name, e.g.
    `experiments/camera_turn.py`'s): DEST/config.json then holds SRC's section under DEST as
    well, so that DEST loads the model SRC trained, and "added" names SRC. A stage that starts
    from another (`init`) must have started from the bundle's own (the same config.json), or
    from the run's, added in the same call. Returns {stage in the bundle: step}."""
    if not os.path.exists(os.path.join(out_dir, "bundle.json")):
        raise MissingFileError(f"no bundle at {out_dir} (missing bundle.json) to add stages to")
    pairs = []
    for entry in stages:
        src_stage, _, dest = entry.partition("=")
        dest = dest or src_stage
        if not src_stage or dest not in STAGES:
            raise InputError(
                f"bad stage {entry!r}: give STAGE or RUN_STAGE=BUNDLE_STAGE, the bundle's stage "
                f"one of {sorted(STAGES)}"
            )
        if src_stage != dest and (
            src_stage not in STAGES or STAGES[src_stage].is_flownet != STAGES[dest].is_flownet
        ):
            raise InputError(
                f"bad stage {entry!r}: {src_stage} and {dest} must both be FlowNet stages or "
                "both PickNet stages"
            )
        pairs.append((src_stage, dest))
    if len({d for _, d in pairs}) != len(pairs):
        raise InputError(f"each bundle stage may be given once, got {stages}")
    sources = {s for s, _ in pairs}
    found = {}
    for stage, dest in pairs:  # every stage is checked first
        src = os.path.join(run_dir, stage)
        path = os.path.join(src, "config.json")
        if not os.path.exists(path):
            raise MissingFileError(f"no trained {stage} stage at {src} (missing config.json)")
        step = manager(src).latest_step()
        with open(path) as f:
            cfg = json.load(f)
        if step is None or step < cfg[stage]["steps"]:
            raise InputError(f"{src} is not a finished {stage} stage (step {step})")
        init = cfg[stage].get("init")
        if init:
            # The init as the bundle will hold it: the run's when it comes along.
            init_dir = os.path.join(run_dir if init in sources else out_dir, init)
            with open(os.path.join(init_dir, "config.json")) as f:
                theirs = json.load(f)
            if theirs.get(init) != cfg.get(init):
                raise InputError(
                    f"{stage} at {src} started from another {init} than the bundle's {init_dir}"
                )
        found[dest] = (src, stage, step)
    steps = {
        dest: _copy_stage(src, out_dir, stage, step, dest)
        for dest, (src, stage, step) in found.items()
    }
    with open(os.path.join(out_dir, "bundle.json")) as f:
        info = json.load(f)
    added = info.setdefault("added", {})
    for dest, step in steps.items():
        stage = found[dest][1]
        added[dest] = {"run": run_dir, "step": step, **({"stage": stage} if stage != dest else {})}
    _write_json(os.path.join(out_dir, "bundle.json"), info)
    return steps


def _copy_stage(src: str, out_dir: str, stage: str, step: int, dest: str | None = None) -> int:
    """OUT/DEST (default: STAGE) replaced by the stage at `src`: its config (with STAGE's
    section also under DEST), metrics and curves, and its parameters at `step` alone. Returns
    the step."""
    dest = dest or stage
    dst = os.path.join(out_dir, dest)
    if os.path.exists(dst):
        shutil.rmtree(dst)
    os.makedirs(dst)
    for name in KEEP:
        if os.path.exists(os.path.join(src, name)):
            shutil.copy2(os.path.join(src, name), os.path.join(dst, name))
    model, cfg = load_trained(src, stage, step)
    if dest != stage:
        _write_json(os.path.join(dst, "config.json"), {**cfg, dest: cfg[stage]})
    save_params(dst, step, nnx.split(model)[1])
    return step


def _write_json(path: str, obj) -> None:
    """Write obj to path atomically: a stop mid-write leaves the old file, never half a new one."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)
