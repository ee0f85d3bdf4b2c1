"""FFAN's train and validation steps: 3DFlowNet (the `flownet` and `align_flownet` stages) and
3DPickNet (`picknet`), registered in `ffan_jax.train.stages`.

Each step is a pure function of (params, opt_state, graph, batch, key), jitted, with the batch
split over the devices of a data mesh (`ffan_jax.train.parallel`). Per-sample randomness comes
from one key per sample, so a sample's augmentation does not depend on the device count.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh

from ffan_jax.data.procedural import procedural_config
from ffan_jax.errors import InputError
from ffan_jax.models.picknet import picknet1_features, picknet2_features
from ffan_jax.policy import FLOW_AVERAGES
from ffan_jax.train.batches import (
    augment_goals,
    map_scenes,
    procedural_mix,
    procedural_pick_mix,
    turn_scenes,
)
from ffan_jax.train.losses import (
    flow_error_mm,
    flow_loss,
    pick_accuracies,
    pick_loss_permutation_min,
)
from ffan_jax.train.parallel import data_parallel_grads, make_sgd_step
from ffan_jax.train.stages import StageContext, StageSteps, register_steps

__all__ = ["make_flownet_eval", "make_flownet_step", "make_picknet_step", "unrolled_flows"]


def make_flownet_step(
    graphdef, tx, cfg: dict, grid: int, mesh: Mesh | None = None, flat=None, stage="flownet"
) -> Callable:
    """The FlowNet train step. With a mesh, the batch is split over its 'data' axis (params
    replicated) and gradients are averaged with pmean; `graph` is then one device's share
    (batch_size / devices graphs), identical on every device since all clouds share one mesh.

    With flownet.procedural in the config, `flat` is the simulator's flat cloth (N, 3) and each
    batch carries "procedural" (B,): 1 where the sample is to be a procedural fold drawn in
    the step (`ffan_jax.data.procedural`), 0 for the dataset's sample. `stage` names the
    config section ("flownet" or "align_flownet")."""
    fcfg = cfg[stage]
    pcfg = (
        procedural_config(fcfg["procedural"].get("generator")) if fcfg.get("procedural") else None
    )
    if pcfg is not None and flat is None:
        raise InputError("flownet.procedural needs the flat cloth (flat=)")
    # Pick weighting for samples without a pick vertex (procedural folds): `flow_loss`.
    top_flow = float(fcfg.get("top_flow_weight", 0.0))

    def loss_fn(params, graph, batch, keys):
        if pcfg is not None:
            batch = procedural_mix(batch, keys, flat, grid, pcfg)
        goal, flow = augment_goals(batch, keys, grid, fcfg["augment"])
        model = nnx.merge(graphdef, params)
        preds = unrolled_flows(model, graph, batch["obs"], goal, fcfg.get("unroll", 1))
        losses = [
            flow_loss(p, flow, batch["pick_vertex"], batch["mask"], fcfg["pick_weight"], top_flow)
            for p in preds
        ]
        loss = sum(losses) / len(losses)
        pred = preds[-1]
        return loss, {"loss": loss, "flow_error_mm": flow_error_mm(pred, flow, batch["mask"])}

    return make_sgd_step(data_parallel_grads(loss_fn, mesh), tx)


def unrolled_flows(model, graph, obs, goal, unroll: int) -> list:
    """Alg. 1 unrolled for training: the summed flow after each of `unroll` passes, pass k
    seeing the observation moved by the flow so far (held constant for the gradient, so each
    pass learns to correct what it is given). The loss averages over the passes, so the first
    pass stays a full estimate and later ones learn to refine (the paper's K)."""
    if unroll < 1:
        raise InputError(f"flownet.unroll must be >= 1, got {unroll}")
    total = jnp.zeros_like(obs)
    out = []
    for _ in range(unroll):
        total = jax.lax.stop_gradient(total) + model(
            graph, obs + jax.lax.stop_gradient(total), goal
        )
        out.append(total)
    return out


def make_flownet_eval(graphdef, cfg: dict, grid: int, stage: str = "flownet") -> Callable:
    fcfg = cfg[stage]

    @jax.jit
    def evaluate(params, graph, batch, key):
        keys = jax.random.split(key, batch["obs"].shape[0])
        goal, flow = augment_goals(batch, keys, grid, fcfg["augment"])
        pred = nnx.merge(graphdef, params)(graph, batch["obs"], goal)
        return {
            "loss": flow_loss(pred, flow, batch["pick_vertex"], batch["mask"], fcfg["pick_weight"]),
            "flow_error_mm": flow_error_mm(pred, flow, batch["mask"]),
        }

    return evaluate


def make_picknet_step(
    graphdef,
    tx,
    cfg: dict,
    flow_fn: Callable | None,
    mesh: Mesh | None = None,
    flat: np.ndarray | None = None,
    grid: int | None = None,
) -> Callable:
    """flow_fn(graph, obs, goal) -> flow (frozen FlowNet), or None to train on ground truth.

    With picknet.procedural in the config, `flat` is the simulator's flat grid x grid cloth
    and each training batch carries "procedural" (B,): 1 where the sample is to be a single
    procedural fold with its grasp, drawn in the step (`procedural_pick_mix`). Validation
    stays on the dataset's samples."""
    pcfg = cfg["picknet"]
    turn = pcfg.get("scene_turn_deg", 0.0)
    if not (isinstance(turn, (int, float)) and 0.0 <= turn <= 180.0):
        raise InputError(f"picknet.scene_turn_deg must be a number in [0, 180], got {turn!r}")
    scene_maps = pcfg.get("scene_maps", "none")
    if scene_maps not in FLOW_AVERAGES:
        raise InputError(
            f"picknet.scene_maps must be one of {tuple(FLOW_AVERAGES)}, got {scene_maps!r}"
        )
    gen = procedural_config(pcfg["procedural"].get("generator")) if pcfg.get("procedural") else None
    if gen is not None and (flat is None or grid is None):
        raise InputError("picknet.procedural needs the flat cloth and its grid (flat=, grid=)")

    def forward(params, graph, batch):
        nets = nnx.merge(graphdef, params)
        flow = (
            batch["flow"]
            if flow_fn is None
            else jax.lax.stop_gradient(flow_fn(graph, batch["obs"], batch["goal"]))
        )
        obs = batch["obs"]
        b = jnp.arange(obs.shape[0])
        l1 = nets["picknet1"].logits(graph, picknet1_features(obs, flow))
        p0 = obs[b, jnp.clip(batch["pick_vertex"][:, 0], 0)]
        p1 = obs[b, jnp.clip(batch["pick_vertex"][:, 1], 0)]
        sg = pcfg["gaussian_sigma"]
        l2a = nets["picknet2"].logits(graph, picknet2_features(obs, flow, p0, sg))
        l2b = nets["picknet2"].logits(graph, picknet2_features(obs, flow, p1, sg))
        return l1, l2a, l2b, flow

    def loss_fn(params, graph, batch, keys=None):
        if keys is not None and gen is not None:
            batch = procedural_pick_mix(batch, keys, flat, grid, gen)
        if keys is not None and turn > 0.0:
            batch = turn_scenes(batch, keys, turn)
        if keys is not None and scene_maps != "none":
            batch = map_scenes(batch, keys, FLOW_AVERAGES[scene_maps])
        l1, l2a, l2b, _ = forward(params, graph, batch)
        loss = pick_loss_permutation_min(
            l1,
            l2a,
            l2b,
            batch["obs"],
            batch["pick_vertex"],
            batch["arms"],
            batch["mask"],
            pcfg["label_sigma"],
            pcfg["pick_weight"],
        )
        return loss, {"loss": loss}

    # `scene_turn_deg` > 0: each training sample's whole scene (observation, goal and true
    # flow) is turned in-plane about the observation's centroid by a uniform angle in +-that
    # many degrees, a symmetry of the task (the pick labels are vertex indices); validation is
    # unturned. 0 (the default): PickNet trains on the samples as stored. `scene_maps` ("none",
    # the default, "half-turn" or "mesh"): each training sample's scene is mapped by one of
    # `ffan_jax.policy.FLOW_AVERAGES[scene_maps]`'s maps, drawn per sample (`map_scenes`), the
    # maps over which the policy's `pick_average` runs PickNet; validation is unmapped.
    step = make_sgd_step(data_parallel_grads(loss_fn, mesh), tx)

    @jax.jit
    def evaluate(params, graph, batch, key):
        del key
        loss, _ = loss_fn(params, graph, batch)
        nets = nnx.merge(graphdef, params)
        l1, _, _, flow = forward(params, graph, batch)
        obs = batch["obs"]
        b = jnp.arange(obs.shape[0])
        pick1 = obs[b, jnp.argmax(l1, -1)]  # (B, 3)
        gt = obs[b[:, None], jnp.clip(batch["pick_vertex"], 0)]  # (B, 2, 3)
        # Net 2, conditioned on the predicted pick 1, must find the other arm's pick.
        l2 = nets["picknet2"].logits(
            graph, picknet2_features(obs, flow, pick1, pcfg["gaussian_sigma"])
        )
        pick2 = obs[b, jnp.argmax(l2, -1)]
        acc1, acc2 = pick_accuracies(gt, batch["arms"], batch["mask"], pick1, pick2, 0.02)
        return {"loss": loss, "pick1_accuracy": acc1, "pick2_accuracy": acc2}

    return step, evaluate


def _flownet_steps(ctx: StageContext):
    step = make_flownet_step(ctx.graphdef, ctx.tx, ctx.cfg, ctx.grid, ctx.mesh, ctx.flat, ctx.stage)
    return step, make_flownet_eval(ctx.graphdef, ctx.cfg, ctx.grid, ctx.stage)


def _picknet_steps(ctx: StageContext):
    flow_fn = None
    if ctx.flownet is not None:
        fgd, fparams = nnx.split(ctx.flownet)
        flow_fn = lambda g, o, gl: nnx.merge(fgd, fparams)(g, o, gl)  # noqa: E731
    return make_picknet_step(ctx.graphdef, ctx.tx, ctx.cfg, flow_fn, ctx.mesh, ctx.flat, ctx.grid)


register_steps("flownet", StageSteps(_flownet_steps, goal_pairs=True))
register_steps("align_flownet", StageSteps(_flownet_steps, goal_pairs=True))
register_steps("picknet", StageSteps(_picknet_steps))
