"""Run directories: the config a stage is trained with, checked on resume, and finished stages
reused from another run or a bundle.

Layout of a run directory (one per stage), beside `ffan_jax.checkpoints`' checkpoints/:
    RUN/config.json      the config sections the stage depends on (`stage_config`)
    RUN/metrics.jsonl    one JSON object per log/validation event
    RUN/reused.json      for a stage put there by `reuse_stage`: where it came from
"""

from __future__ import annotations

import json
import os
import shutil

import jax
from flax import nnx

from ffan_jax.cache import config_hash, differing_keys
from ffan_jax.checkpoints import load_trained, manager, save_params, stage_info
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.train.batches import procedural_only

__all__ = ["check_run_config", "init_params", "reuse_stage", "stage_config"]


def stage_config(cfg: dict, stage: str) -> dict:
    """The config sections a stage's training depends on: its own, the FlowNet stage a PickNet
    reads its flow from, and the stage it starts from (`init`)."""
    keep = {"seed", "data", stage}
    flow_stage = stage_info(stage).flow_stage
    if flow_stage is not None:
        keep.add(flow_stage)
    if cfg.get(stage, {}).get("init"):
        keep.add(cfg[stage]["init"])
    return {k: v for k, v in cfg.items() if k in keep}


def check_run_config(run_dir: str, cfg: dict, stage: str, resume: bool) -> None:
    """Check RUN/config.json against this config (or write it), on the first process only.

    In a multi-process run every process used to do this. One could then read the file while
    another was rewriting it (a JSONDecodeError), or find the checkpoints the first process had
    just begun, and stop at start-up while its peer waited for it in the first collective until
    the exit barrier timed out: the intermittent failure of
    `tests/test_parallel.py::test_two_processes_match_one` (docs/scaling.md). Now the first
    process checks and writes the file atomically, and the others wait for it at a barrier.
    """
    if jax.process_index() == 0:
        _check_and_write_run_config(run_dir, cfg, stage, resume)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"ffan run config {stage}")


def _check_and_write_run_config(run_dir: str, cfg: dict, stage: str, resume: bool) -> None:
    path = os.path.join(run_dir, "config.json")
    want = stage_config(cfg, stage)
    if os.path.exists(path):
        with open(path) as f:
            have = json.load(f)
        if have != want:
            diff = differing_keys(have, want)
            raise InputError(
                f"{path} was written by a different config (hash {config_hash(have)}, this "
                f"config's is {config_hash(want)}; differs in {diff}); use another run "
                "directory"
            )
        if not resume and os.path.isdir(os.path.join(run_dir, "checkpoints")):
            raise InputError(f"{run_dir} already holds a run; pass --resume to continue it")
    os.makedirs(run_dir, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(want, f, indent=1, sort_keys=True)
    os.replace(tmp, path)  # a reader sees the old file or the new one, never a part


def _same_stage_config(have: dict, want: dict) -> bool:
    """Stage configs equal, the dataset compared by its directory's name (folds-HASH in the
    cache is keyed by the data config, so the same name under another FFAN_HOME is the same
    data)."""

    def norm(c):
        c = json.loads(json.dumps(c))
        if isinstance(c.get("data"), dict) and c["data"].get("dir"):
            c["data"]["dir"] = os.path.basename(os.path.normpath(c["data"]["dir"]))
        return c

    return norm(have) == norm(want)


def _never_read_the_data(c: dict, stage: str) -> bool:
    """A FlowNet stage config whose training drew every sample procedurally (and so did the
    stage it started from): the simulator data was its validation split alone, so its
    parameters do not depend on it. The grid still matters (the generator folds that mesh)."""
    if not stage_info(stage).is_flownet or not procedural_only(c.get(stage, {})):
        return False
    init = c[stage].get("init")
    return init is None or _never_read_the_data(c, init)


def reuse_stage(src: str, cfg: dict, run_dir: str, stage: str) -> int:
    """Put the finished stage at `src` (a bundle's or another run's stage directory) into
    `run_dir` as this config's `stage`, parameters only, so that `train_stage` (resuming) goes
    on to the next stages without training it again. Its config.json must equal this config's
    for the stage (`stage_config`; the dataset by its cache name) and its checkpoint must be
    the stage's last step. A FlowNet stage trained on procedural folds alone may also come from
    a run on another dataset of the same grid (`_never_read_the_data`); `reused.json` then
    names the dataset its validation rows were measured on. Returns that step."""
    path = os.path.join(src, "config.json")
    if not os.path.exists(path):
        raise MissingFileError(f"no trained stage at {src} (missing config.json)")
    with open(path) as f:
        have = json.load(f)
    want = stage_config(cfg, stage)
    diff = differing_keys(have, want)
    same = _same_stage_config(have, want)
    # Another dataset of the same grid, for a stage whose parameters cannot depend on it.
    other_data = (
        not same
        and diff == ["data"]
        and have["data"].get("grid") == want["data"].get("grid")
        and _never_read_the_data(have, stage)
        and _never_read_the_data(want, stage)
    )
    if not (same or other_data):
        raise InputError(
            f"{src} was trained with another {stage} config (hash {config_hash(have)}, this "
            f"config's is {config_hash(want)}; differs in {diff}): it cannot stand for this "
            "run's stage"
        )
    step = manager(src).latest_step()
    if step is None or step < cfg[stage]["steps"]:
        raise InputError(
            f"{src} is not a finished {stage} stage (step {step} of {cfg[stage]['steps']})"
        )
    model, _ = load_trained(src, stage, step)
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(want, f, indent=1, sort_keys=True)
    for name in ("metrics.jsonl", "curves.png"):
        if os.path.exists(os.path.join(src, name)):
            shutil.copy2(os.path.join(src, name), os.path.join(run_dir, name))
    note = {"from": os.path.abspath(src), "step": step}
    if other_data:
        note["validated_on_data"] = have["data"]  # its metrics.jsonl rows are on that dataset
    with open(os.path.join(run_dir, "reused.json"), "w") as f:
        json.dump(note, f, indent=1)
    save_params(run_dir, step, nnx.split(model)[1])
    return step


def init_params(init: str, init_dir: str | None, stage: str, cfg: dict, params):
    """The trained parameters of stage `init` (at `init_dir`) to start `stage` from; the two
    model configs must be equal, or, with the stage's `init_partial`, the stage's model may add
    modules to the init's: every trained parameter is then carried over (same path and shape)
    and the added ones keep their fresh values (`params`)."""
    if init_dir is None:
        raise InputError(f"{stage} starts from the trained {init} stage: pass init_dir")
    partial = cfg[stage].get("init_partial", False)
    if not isinstance(partial, bool):
        raise InputError(f"{stage}.init_partial must be true or false, got {partial!r}")
    if not partial and cfg[stage].get("model") != cfg[init].get("model"):
        raise InputError(
            f"{stage}.model {cfg[stage].get('model')} must equal {init}.model "
            f"{cfg[init].get('model')} to start from it"
        )
    model, _ = load_trained(init_dir, init)
    trained = nnx.split(model)[1]
    if not partial:
        return trained
    fresh = dict(nnx.to_flat_state(params))
    old = dict(nnx.to_flat_state(trained))
    misfit = [p for p, v in old.items() if p not in fresh or fresh[p][...].shape != v[...].shape]
    if misfit:
        raise InputError(
            f"{stage} cannot start from {init}: {len(misfit)} of its trained parameters have no "
            f"place of that shape in {stage}.model (first: {'/'.join(map(str, misfit[0]))})"
        )
    fresh.update(old)
    return nnx.from_flat_state(fresh)
