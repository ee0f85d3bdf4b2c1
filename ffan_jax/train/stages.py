"""What each training stage's steps are: stage name -> `StageSteps`, the registry `train_stage`
builds a stage's train and validation steps from.

A stage's model and its place among the other stages (which FlowNet a PickNet reads) are in
`ffan_jax.checkpoints.STAGES`, since loading a checkpoint needs them and not the training
code. FFAN's stages register their steps in `ffan_jax.train.steps`; the FFN baseline's in
`ffan_jax.baselines.ffn.train`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
from jax.sharding import Mesh

from ffan_jax.errors import InputError

__all__ = ["STEPS", "StageContext", "StageSteps", "register_steps", "stage_steps"]


@dataclasses.dataclass(frozen=True)
class StageContext:
    """What a stage's step builder is given.

    flownet: for a PickNet stage on predicted flow, its trained (frozen) FlowNet; else None.
    flat: the flat cloth (N, 3) when the stage draws procedural samples (`procedural`), else
    None.
    """

    stage: str
    cfg: dict
    graphdef: object
    tx: object
    grid: int
    mesh: Mesh | None
    flat: np.ndarray | None = None
    flownet: object | None = None


@dataclasses.dataclass(frozen=True)
class StageSteps:
    """build(ctx) -> (step, evaluate): step(params, opt_state, graph, batch, key) ->
    (params, opt_state, metrics); evaluate(params, graph, batch, key) -> metrics.

    check(stage_cfg): raises ValueError on settings the stage does not support, before the run
    directory is touched. goal_pairs: also validate on the goal sets' pairs (FFAN's FlowNets).
    """

    build: Callable[[StageContext], tuple[Callable, Callable]]
    check: Callable[[dict], None] | None = None
    goal_pairs: bool = False


STEPS: dict[str, StageSteps] = {}


def register_steps(stage: str, steps: StageSteps) -> None:
    """Add a stage's steps to `STEPS`."""
    if stage in STEPS and STEPS[stage] != steps:
        raise InputError(f"the steps of stage {stage!r} are already registered")
    STEPS[stage] = steps


def stage_steps(stage: str) -> StageSteps:
    """The registered steps of a stage; a clear ValueError for an unknown one."""
    if stage not in STEPS:
        raise InputError(
            f"no training steps for stage {stage!r}; registered: {list(STEPS)} (the FFN "
            "baseline's register on `import ffan_jax.baselines.ffn`)"
        )
    return STEPS[stage]
