"""Policies from a bundle: the settings files a bundle carries (policy.json,
camera_policy.json), the method registry (`METHODS`) and `load_policy`, with FFAN's loaders for
mesh and camera input registered (`ffan_jax.checkpoints`)."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable

from flax import nnx

from ffan_jax.align.ransac import RansacConfig
from ffan_jax.checkpoints.store import BASELINE_HINT, load_trained, stage_info
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.policy import FLOW_AVERAGES, PolicyConfig, make_policy

__all__ = [
    "BUNDLED_POLICY_FIELDS",
    "CAMERA_ONLY_FIELDS",
    "CAMERA_POLICY_FIELDS",
    "METHODS",
    "bundled_policy",
    "camera_policy_settings",
    "load_flow_and_picks",
    "load_policy",
    "register_method",
]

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
        "search_batch",
        "search_score",
        "search_top",
        "search_place",
        "shape_rounds",
        "shape_max_deg",
        "shape_sigma",
        "shape_grid",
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
        raise InputError(f"unknown method {method!r}; choose from {list(METHODS)} {BASELINE_HINT}")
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
CAMERA_ONLY_FIELDS = ("search_points", "fit_turns", "pick_reach", "place_fit")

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
    them, else its mesh-trained ones (and CKPT/camera_align_flownet, CKPT/camera_final_flownet
    as the first and second passes' FlowNets when it has them), run on the observed and goal
    clouds' neighbour graphs, with the settings of CKPT/camera_policy.json (else K from
    policy.json) under explicit overrides."""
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
    place_fit = int(settings.pop("place_fit", 0))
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
    final_dir = os.path.join(ckpt_dir, "camera_final_flownet")
    if os.path.isdir(final_dir):  # the second pass's FlowNet (the picks' and places' flow)
        final_net, _ = load_trained(final_dir, "camera_final_flownet")
        graphdefs["final_flownet"], params["final_flownet"] = nnx.split(final_net)
    policy = make_camera_policy(graphdefs, cfg, k, search_points, fit_turns, pick_reach, place_fit)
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
            "place_fit": place_fit,
            "k": k,
        },
        "flow_stage": flow_stage,
        "pick_stage": pick_stage,
        "flownet_config": fcfg[flow_stage]["model"],
        "picknet_config": pcfg[pick_stage]["model"],
        "grid": fcfg["data"]["grid"],
    }
    info["align_flownet"] = "align_flownet" in params
    info["final_flownet"] = "final_flownet" in params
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
