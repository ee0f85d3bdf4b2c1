"""Checkpoints: the on-disk form of training runs and bundles, and the public way to load them.

A run (or bundle) holds one directory per training stage:

    STAGE/config.json       the config sections the stage was trained with
    STAGE/checkpoints/N/    orbax: params, optimizer state and data position (a training
                            checkpoint), or params alone (`save_params`: what a bundle ships)

and a bundle may add `policy.json`, the policy settings validated for it (`bundled_policy`).

Two registries make the format open to other methods without branches here:

- `STAGES`: stage name -> `Stage`, what its checkpoint holds (how to build its model(s) from the
  config) and how it relates to the other stages. FFAN's three stages are registered below.
- `METHODS`: method name -> policy loader, used by `load_policy`. FFAN's four methods are
  registered below.

The FabricFlowNet baseline adds its stages and its method on `import ffan_jax.baselines.ffn`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable

import orbax.checkpoint as ocp
from flax import nnx

from ffan_jax.align.ransac import RansacConfig
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.models import create_model
from ffan_jax.policy import FLOW_AVERAGES, PolicyConfig, make_policy

__all__ = [
    "BUNDLED_POLICY_FIELDS",
    "CAMERA_POLICY_FIELDS",
    "METHODS",
    "STAGES",
    "Stage",
    "build_stage",
    "bundled_policy",
    "camera_policy_settings",
    "flow_stages",
    "load_flow_and_picks",
    "load_policy",
    "load_trained",
    "manager",
    "params_only",
    "register_method",
    "register_stage",
    "restore_state",
    "save_params",
    "save_state",
    "stage_info",
]

_BASELINE_HINT = "(the FFN baseline's register on `import ffan_jax.baselines.ffn`)"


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
        raise InputError(f"unknown stage {name!r}; choose from {list(STAGES)} {_BASELINE_HINT}")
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


# ---------------------------------------------------------------------------- policies
# Settings a bundle's policy.json may carry: `ffan bundle` chose them on validation data.
BUNDLED_POLICY_FIELDS = frozenset(
    {
        "iterations",
        "min_action",
        "min_pick_separation",
        "first_pass",
        "search_angles",
        "search_refine",
        "search_hypotheses",
        "search_score",
        "search_top",
        "search_place",
        "shape_rounds",
        "shape_max_deg",
        "shape_sigma",
        "shape_static",
        "shape_guard",
        "keep_identity",
        "identity_tolerance",
        "turns",
        "flow_average",
        "pick_average",
        "pick_combine",
    }
)


def bundled_policy(ckpt_dir: str) -> dict:
    """The `PolicyConfig` fields of CKPT/policy.json ({} without one; its "_" notes left out).
    Raises ValueError on a field PolicyConfig has not, or an unknown `flow_average` or
    `pick_average`."""
    return _policy_file(os.path.join(ckpt_dir, "policy.json"), BUNDLED_POLICY_FIELDS, "policy")


def _policy_file(path: str, fields, kind: str) -> dict:
    """A bundle's settings file: its fields ({} without the file; "_" notes left out), each in
    `fields`, `flow_average` and `pick_average` known; else an error naming the file."""
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            settings = {k: v for k, v in json.load(f).items() if not k.startswith("_")}
    except (json.JSONDecodeError, AttributeError) as e:
        raise InputError(f"{path}: not a JSON object of {kind} settings ({e})") from None
    unknown = set(settings) - fields
    if unknown:
        raise InputError(f"{path}: unknown {kind} fields {sorted(unknown)}")
    for field in ("flow_average", "pick_average"):
        if settings.get(field, "none") not in FLOW_AVERAGES:
            raise InputError(f"{path}: unknown {field} {settings[field]!r}")
    return settings


# method -> loader(ckpt_dir, method, **overrides) -> (policy, params, info); see `load_policy`.
METHODS: dict[str, Callable] = {}


def register_method(name: str, loader: Callable) -> None:
    """Add a method to `METHODS`."""
    if name in METHODS and METHODS[name] is not loader:
        raise InputError(f"method {name!r} is already registered")
    METHODS[name] = loader


def load_policy(ckpt_dir: str, method: str = "ffan", **overrides):
    """Load a trained method from a checkpoint directory and build its policy.

    Returns (policy, params, info): policy(params, obs, goal, graph, key) -> Action (not yet
    jitted), and info with the policy config, the model configs and the cloth's grid.
    overrides go to the method's policy config (e.g. iterations=1 for FFAN).
    """
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose from {list(METHODS)} {_BASELINE_HINT}")
    if not os.path.isdir(ckpt_dir):
        raise MissingFileError(f"checkpoint directory {ckpt_dir} not found")
    return METHODS[method](ckpt_dir, method, **overrides)


def load_flow_and_picks(ckpt_dir: str, pick_stage: str):
    """(flownet, its config, picknets, their config) of a bundle's PickNet stage and the
    FlowNet stage it reads (`Stage.flow_stage`), refused when the PickNet was trained on another
    FlowNet config."""
    flow_stage = stage_info(pick_stage).flow_stage
    flownet, fcfg = load_trained(os.path.join(ckpt_dir, flow_stage), flow_stage)
    picknets, pcfg = load_trained(os.path.join(ckpt_dir, pick_stage), pick_stage)
    if pcfg.get(flow_stage, {}).get("model") != fcfg[flow_stage]["model"]:
        raise InputError(
            f"{ckpt_dir}: the {pick_stage} was trained with a different {flow_stage} config "
            f"({pcfg.get(flow_stage, {}).get('model')} vs {fcfg[flow_stage]['model']})"
        )
    return flownet, fcfg, picknets, pcfg


def _load_ffan(ckpt_dir: str, method: str, **overrides):
    """FFAN from CKPT/{flownet,picknet} (and CKPT/align_flownet, the alignment's FlowNet, when
    the bundle has one), with the settings of CKPT/policy.json under explicit overrides."""
    flownet, fcfg, picknets, pcfg = load_flow_and_picks(ckpt_dir, "picknet")
    # A checkpoint may carry the policy settings validated for it (e.g. K, chosen on the
    # validation flow error as the paper does); explicit overrides win.
    for name in CAMERA_ONLY_FIELDS:
        if name in overrides:
            raise InputError(f"{name} is the camera policy's setting (--input camera)")
    overrides = {**bundled_policy(ckpt_dir), **overrides}
    ransac = overrides.pop("ransac", RansacConfig(in_plane=True))
    cfg = PolicyConfig(
        align=method not in ("ffan-noalign", "ffan-gtflow"),
        correspondence="gt" if method == "ffan-gt" else "estimated",
        flow="gt" if method == "ffan-gtflow" else "predicted",
        gaussian_sigma=pcfg["picknet"]["gaussian_sigma"],
        ransac=ransac,
        **overrides,
    )
    fgd, fparams = nnx.split(flownet)
    pgd, pparams = nnx.split(picknets)
    graphdefs, params = {"flownet": fgd, "picknet": pgd}, {"flownet": fparams, "picknet": pparams}
    align_dir = os.path.join(ckpt_dir, "align_flownet")
    if os.path.isdir(align_dir):  # the alignment's own FlowNet (`make_policy`)
        align_net, _ = load_trained(align_dir, "align_flownet")
        graphdefs["align_flownet"], params["align_flownet"] = nnx.split(align_net)
    policy = make_policy(graphdefs, cfg)
    info = {
        "ckpt": ckpt_dir,
        "method": method,
        "policy": dataclasses.asdict(cfg),
        "flownet_config": fcfg["flownet"]["model"],
        "picknet_config": pcfg["picknet"]["model"],
        "grid": fcfg["data"]["grid"],
        "align_flownet": "align_flownet" in params,
    }
    return policy, params, info


# `make_camera_policy`'s own settings, which the mesh policy refuses.
CAMERA_ONLY_FIELDS = ("search_points", "fit_turns", "pick_reach")

# The camera policy's settings a bundle may carry in CKPT/camera_policy.json: the
# `PolicyConfig` fields the camera policy has and `CAMERA_ONLY_FIELDS`.
CAMERA_POLICY_FIELDS = (
    BUNDLED_POLICY_FIELDS
    - {
        "shape_max_deg",
        "shape_sigma",
        "shape_static",
        "shape_guard",
        "identity_tolerance",
        "turns",
    }
) | set(CAMERA_ONLY_FIELDS)


def camera_policy_settings(ckpt_dir: str) -> dict:
    """The fields of CKPT/camera_policy.json ({} without one; "_" notes left out); a field not
    in `CAMERA_POLICY_FIELDS`, or an unknown average, is an error."""
    path = os.path.join(ckpt_dir, "camera_policy.json")
    return _policy_file(path, CAMERA_POLICY_FIELDS, "camera policy")


def _load_ffan_camera(ckpt_dir: str, method: str, **overrides):
    """FFAN on camera clouds (`ffan_jax.policy.camera`, issue 17): the bundle's FlowNet and
    PickNets trained on camera clouds (CKPT/camera_flownet, CKPT/camera_picknet) when it has
    them, else its mesh-trained ones, run on the observed and goal clouds' neighbour graphs,
    with the settings of CKPT/camera_policy.json (else K from policy.json) under explicit
    overrides."""
    from ffan_jax.policy.camera import make_camera_policy
    from ffan_jax.sim.observe import cloud_for_pixel

    if os.path.isdir(os.path.join(ckpt_dir, "camera_picknet")):  # both trained on clouds
        flow_stage, pick_stage = "camera_flownet", "camera_picknet"
        flownet, fcfg, picknets, pcfg = load_flow_and_picks(ckpt_dir, pick_stage)
    else:
        pick_stage = "picknet"
        flownet, fcfg, picknets, pcfg = load_flow_and_picks(ckpt_dir, pick_stage)
        flow_stage = "flownet"
        if os.path.isdir(os.path.join(ckpt_dir, "camera_flownet")):
            flownet, fcfg = load_trained(os.path.join(ckpt_dir, "camera_flownet"), "camera_flownet")
            flow_stage = "camera_flownet"
    k = int(fcfg[flow_stage].get("camera", {}).get("k", 8))
    settings = camera_policy_settings(ckpt_dir)
    if not settings and "iterations" in bundled_policy(ckpt_dir):
        settings = {"iterations": bundled_policy(ckpt_dir)["iterations"]}
    unknown = set(overrides) - CAMERA_POLICY_FIELDS - {"ransac"}
    if unknown:
        raise InputError(f"the camera policy has no settings {sorted(unknown)}")
    settings = {**settings, **overrides}
    oracle = method == "ffan-gtflow-camera"
    if oracle:  # the exact flow of each observed point, no alignment (as ffan-gtflow)
        settings.update(align=False, flow="gt")
    search_points = settings.pop("search_points", None)
    fit_turns = int(settings.pop("fit_turns", 1))
    pick_reach = float(settings.pop("pick_reach", 0.0))
    cfg = PolicyConfig(
        gaussian_sigma=pcfg[pick_stage]["gaussian_sigma"],
        ransac=settings.pop("ransac", RansacConfig(in_plane=True)),
        **settings,
    )
    fgd, fparams = nnx.split(flownet)
    pgd, pparams = nnx.split(picknets)
    # The top camera the FlowNet was trained for: 64 px of 8.4 mm on the table, or as many
    # more as its pixel is finer (`CameraSamples.pixel`).
    cloud = cloud_for_pixel(float(fcfg[flow_stage].get("camera", {}).get("pixel", 0.0084)))
    graphdefs, params = {"flownet": fgd, "picknet": pgd}, {"flownet": fparams, "picknet": pparams}
    align_dir = os.path.join(ckpt_dir, "camera_align_flownet")
    if os.path.isdir(align_dir):  # the first pass's FlowNet, trained on near-aligned goals
        align_net, _ = load_trained(align_dir, "camera_align_flownet")
        graphdefs["align_flownet"], params["align_flownet"] = nnx.split(align_net)
    policy = make_camera_policy(graphdefs, cfg, k, search_points, fit_turns, pick_reach)
    info = {
        "ckpt": ckpt_dir,
        "method": method,
        "input": "camera",
        # Picks are observed points, between the mesh's vertices: the simulator grasps the
        # cloth at them (`ClothConfig.grasp_at`), as a gripper would, not at the nearest vertex.
        "grasp_at": "point",
        "cloud": dataclasses.asdict(cloud),
        "policy": {
            **dataclasses.asdict(cfg),
            "search_points": search_points,
            "fit_turns": fit_turns,
            "pick_reach": pick_reach,
            "k": k,
        },
        "flow_stage": flow_stage,
        "pick_stage": pick_stage,
        "flownet_config": fcfg[flow_stage]["model"],
        "picknet_config": pcfg[pick_stage]["model"],
        "grid": fcfg["data"]["grid"],
    }
    info["align_flownet"] = "align_flownet" in params
    if oracle:  # `evaluate` gives it the goal as the observed points moved by their exact flow
        info["goal_input"] = "exact-flow"
    return policy, params, info


# ffan: estimated correspondence; ffan-gt: RANSAC on ground-truth correspondence;
# ffan-noalign: no alignment step (the paper's aligned-goal setting, Table I);
# ffan-gtflow: an oracle FlowNet, the index-matched goal - obs, with the trained PickNet: the
# bound on what a better FlowNet can give.
for _m in ("ffan", "ffan-gt", "ffan-noalign", "ffan-gtflow"):
    register_method(_m, _load_ffan)
# ffan-camera: FFAN on the camera's clouds, no mesh (issue 17, docs/camera.md);
# ffan-gtflow-camera: its oracle FlowNet, each observed point's exact flow (from the simulator's
# mesh states) with the PickNets on the cloud: the bound on what a better camera FlowNet gives.
for _m in ("ffan-camera", "ffan-gtflow-camera"):
    register_method(_m, _load_ffan_camera)
