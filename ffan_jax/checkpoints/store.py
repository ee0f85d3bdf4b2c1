"""Runs and bundles on disk: the stage registry (`STAGES`) and the orbax checkpoints of each
stage's params, optimizer state and data position (`ffan_jax.checkpoints`)."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable

import orbax.checkpoint as ocp
from flax import nnx

from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.models import create_model

__all__ = [
    "STAGES",
    "Stage",
    "build_stage",
    "flow_stages",
    "load_trained",
    "manager",
    "one_model",
    "params_only",
    "pick_pair",
    "register_stage",
    "restore_params",
    "restore_state",
    "save_params",
    "save_state",
    "stage_info",
]

BASELINE_HINT = "(the FFN baseline's register on `import ffan_jax.baselines.ffn`)"


# ---------------------------------------------------------------------------- stages
@dataclasses.dataclass(frozen=True)
class Stage:
    """A training stage, as far as its checkpoint is concerned.

    build(cfg) -> the stage's model: one nnx.Module, or an nnx.Dict of named ones.
    flow_stage: a PickNet stage's FlowNet stage (its flow input); None for a FlowNet stage.
    """

    name: str
    build: Callable[[dict], nnx.Module]
    flow_stage: str | None = None

    @property
    def is_flownet(self) -> bool:
        return self.flow_stage is None


STAGES: dict[str, Stage] = {}


def register_stage(stage: Stage) -> None:
    """Add a stage to `STAGES` (in training order: `ffan train --stage all` follows it)."""
    if stage.name in STAGES and STAGES[stage.name] != stage:
        raise InputError(f"stage {stage.name!r} is already registered")
    STAGES[stage.name] = stage


def stage_info(name: str) -> Stage:
    """The registered `Stage` of that name; a clear ValueError for an unknown one."""
    if name not in STAGES:
        raise InputError(f"unknown stage {name!r}; choose from {list(STAGES)} {BASELINE_HINT}")
    return STAGES[name]


def flow_stages() -> dict[str, str]:
    """{PickNet stage: the FlowNet stage it reads its flow from}, over the registered stages."""
    return {s.name: s.flow_stage for s in STAGES.values() if s.flow_stage is not None}


def build_stage(stage: str, cfg: dict) -> nnx.Module:
    """A stage's freshly initialised model(s), from the run's full config."""
    return stage_info(stage).build(cfg)


def one_model(model: str, stage: str) -> Callable[[dict], nnx.Module]:
    """build(cfg) for a stage of one model, `model` from cfg[stage]["model"]."""
    return lambda cfg: create_model(model, cfg[stage]["model"], seed=cfg["seed"])


def pick_pair(prefix: str, stage: str) -> Callable[[dict], nnx.Module]:
    """build(cfg) for a PickNet stage: {"picknet1", "picknet2"} from the models PREFIXpicknet1
    and PREFIXpicknet2 on cfg[stage]["model"], seeded seed + 1 and seed + 2."""

    def build(cfg: dict) -> nnx.Module:
        m, seed = cfg[stage]["model"], cfg["seed"]
        return nnx.Dict(
            {
                "picknet1": create_model(f"{prefix}picknet1", m, seed=seed + 1),
                "picknet2": create_model(f"{prefix}picknet2", m, seed=seed + 2),
            }
        )

    return build


register_stage(Stage("flownet", one_model("flownet", "flownet")))
# The alignment's FlowNet: FFAN's FlowNet fine-tuned on near-aligned goals (docs/alignment.md).
register_stage(Stage("align_flownet", one_model("flownet", "align_flownet")))
register_stage(Stage("picknet", pick_pair("", "picknet"), flow_stage="flownet"))
# FFAN's FlowNet on camera clouds (issue 17, docs/camera.md): the `ffan-camera` method's.
register_stage(Stage("camera_flownet", one_model("flownet", "camera_flownet")))
register_stage(Stage("camera_align_flownet", one_model("flownet", "camera_align_flownet")))
# The camera policy's second pass (the flow the picks and places come from), when it has its own.
register_stage(Stage("camera_final_flownet", one_model("flownet", "camera_final_flownet")))
register_stage(
    Stage("camera_picknet", pick_pair("", "camera_picknet"), flow_stage="camera_flownet")
)


# ---------------------------------------------------------------------------- orbax
def manager(run_dir: str, keep: int = 3) -> ocp.CheckpointManager:
    """The orbax manager of RUN/checkpoints (synchronous; the newest `keep` steps kept)."""
    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(run_dir, "checkpoints")),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False
        ),
    )


def save_state(mgr, step: int, params, opt_state, position: dict) -> None:
    """A training checkpoint: params and optimizer state, with the data position."""
    mgr.save(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave({"params": params, "opt_state": opt_state}),
            position=ocp.args.JsonSave(position),
        ),
    )
    mgr.wait_until_finished()


def _unreadable(mgr, step: int, e: Exception) -> ValueError:
    return ValueError(
        f"checkpoint {mgr.directory}/{step} is unreadable or does not match "
        f"the model: {type(e).__name__}: {str(e)[:300]}"
    )


def restore_state(mgr, step: int, params, opt_state):
    """(params, opt_state, position) of a training checkpoint, into the given templates."""
    try:
        out = mgr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore({"params": params, "opt_state": opt_state}),
                position=ocp.args.JsonRestore(),
            ),
        )
    except Exception as e:  # orbax raises many types for truncated or foreign files
        raise _unreadable(mgr, step, e) from e
    return out["state"]["params"], out["state"]["opt_state"], out["position"]


def save_params(run_dir: str, step: int, params) -> None:
    """Write parameters alone (no optimizer state) as RUN/checkpoints/STEP: what `ffan bundle`
    ships, a third of a training checkpoint; `load_trained` reads either."""
    mgr = manager(run_dir, keep=1)
    mgr.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(params)))
    mgr.wait_until_finished()
    mgr.close()


def params_only(mgr, step: int) -> bool:
    """True for a checkpoint of parameters alone (`save_params`: a bundle's)."""
    return os.path.isdir(os.path.join(str(mgr.directory), str(step), "params"))


def restore_params(mgr, step: int, params):
    """The parameters of either kind of checkpoint, into the template `params`; a training
    checkpoint's optimizer state is not read."""
    try:
        if params_only(mgr, step):
            args = ocp.args.Composite(params=ocp.args.StandardRestore(params))
            return mgr.restore(step, args=args)["params"]
        item = {"params": params}
        restore = ocp.args.PyTreeRestore(
            item=item,
            restore_args=ocp.checkpoint_utils.construct_restore_args(item),
            partial_restore=True,
        )
        return mgr.restore(step, args=ocp.args.Composite(state=restore))["state"]["params"]
    except Exception as e:  # orbax raises many types for truncated or foreign files
        raise _unreadable(mgr, step, e) from e


def load_trained(run_dir: str, stage: str, step: int | None = None):
    """Rebuild a stage's model(s) from RUN/config.json and restore the latest (or given) step.

    Returns (model, config): the FlowNet of a flow stage, or {"picknet1", "picknet2"} for a
    pick stage.
    """
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise MissingFileError(f"no trained run at {run_dir} (missing config.json)")
    with open(path) as f:
        cfg = json.load(f)
    if stage not in cfg:
        raise InputError(f"{run_dir} holds no {stage} stage (config has {sorted(cfg)})")
    graphdef, params = nnx.split(build_stage(stage, cfg))
    mgr = manager(run_dir)
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise MissingFileError(f"no checkpoint under {run_dir}/checkpoints")
    params = restore_params(mgr, step, params)
    mgr.close()
    return nnx.merge(graphdef, params), cfg
