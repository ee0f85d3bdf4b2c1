"""`ffan train`: every stage of an experiment config, in one run directory, resumable.

`train_experiment` puts each stage in RUN/STAGE (default RUN = FFAN_HOME/runs/NAME-HASH, linked
from runs/NAME), checks that the dataset the stages read is there and was made by today's
simulator, takes finished stages from elsewhere when asked (`reuse`), and trains the rest in
the registered order (`ffan_jax.checkpoints.STAGES`).
"""

from __future__ import annotations

import json
import os
import sys

from ffan_jax.checkpoints import STAGES, flow_stages, stage_info
from ffan_jax.data import cache as data_cache
from ffan_jax.data.generate import DataConfig, check_simulator
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.train.batches import procedural_only
from ffan_jax.train.parallel import scale_for_devices
from ffan_jax.train.runs import reuse_stage
from ffan_jax.train.trainer import train_stage

__all__ = ["link_run", "train_experiment"]


def train_experiment(
    cfg: dict,
    *,
    stage: str = "all",
    run_dir: str | None = None,
    resume: bool = False,
    reuse: list[str] = (),
    scale_batch: bool = False,
) -> dict:
    """Train `stage` ("all": every stage the config has) of the experiment `cfg`.

    reuse: "STAGE=DIR" items, a finished stage taken from DIR (`reuse_stage`). scale_batch:
    batch size and learning rate x the device count (`scale_for_devices`). Returns
    {"run_dir": RUN, STAGE: its last validation metrics, ...}.
    """
    if stage not in ("all", *cfg):
        raise InputError(f"config {cfg['name']} has no {stage} stage")
    stages = [s for s in STAGES if s in cfg] if stage == "all" else [stage_info(stage).name]
    if scale_batch:
        import jax

        cfg = scale_for_devices(cfg, stages, jax.device_count())
    run = run_dir or data_cache.run_dir(cfg)  # FFAN_HOME/runs/NAME-HASH by default
    cfg = data_cache.resolve_data_dir(cfg)
    needs_data = [s for s in stages if not (stage_info(s).is_flownet and procedural_only(cfg[s]))]
    if needs_data:
        config_json = os.path.join(cfg["data"]["dir"], "config.json")
        if not os.path.exists(config_json):
            raise MissingFileError(
                f"no dataset at {cfg['data']['dir']}; run `make data` (or `make train`, which "
                "generates it first)"
            )
        with open(config_json) as f:  # a dataset made by another simulator is refused
            check_simulator(cfg["data"]["dir"], DataConfig.from_json(json.load(f)))
    if not run_dir:  # linked from runs/NAME in the working directory
        link_run(os.path.join("runs", cfg["name"]), run)
    out = {"run_dir": run}
    for item in reuse:
        name, sep, src = item.partition("=")
        if not sep or name not in cfg or name not in STAGES:
            raise InputError(f"--reuse wants STAGE=DIR with a stage of this config, got {item!r}")
        dst = os.path.join(run, name)
        if not os.path.isdir(os.path.join(dst, "checkpoints")):  # already there on a rerun
            print(f"reusing {name} from {src} (step {reuse_stage(src, cfg, dst, name)})")
    for s in stages:
        init = cfg[s].get("init")
        out[s] = train_stage(
            cfg,
            os.path.join(run, s),
            s,
            resume=resume or any(r.startswith(s + "=") for r in reuse),
            flownet_dir=os.path.join(run, flow_stages().get(s, "flownet")),
            init_dir=os.path.join(run, init) if init else None,
        )
    return out


def link_run(link: str, target: str) -> None:
    """Point the symlink `link` at `target` (a real directory there is left alone). The new
    link is made beside it and renamed over it, so two runs of one config name started
    together (two A/B arms) do not fail on each other's link: the last one started wins."""
    if os.path.islink(link):
        if os.readlink(link) == target:
            return
    elif os.path.exists(link):
        print(f"ffan: {link} is a directory, not a link; left as it is", file=sys.stderr)
        return
    os.makedirs(os.path.dirname(link) or ".", exist_ok=True)
    tmp = f"{link}.{os.getpid()}.tmp"
    if os.path.lexists(tmp):
        os.remove(tmp)
    os.symlink(target, tmp)
    os.replace(tmp, link)
