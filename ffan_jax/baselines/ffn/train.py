"""Training of the FabricFlowNet baseline on the same fold dataset as FFAN.

Each batch of point-cloud samples (obs, goal, pick vertices) becomes FFN's inputs inside the
jitted step: both clouds are rendered to top-down depth images (`ffan_jax.baselines.ffn.raster`),
and the ground-truth pixel flow is each observed vertex's projected displacement (particle identity,
as FFN), interpolated over the visible triangle at every cloth pixel.

- FlowNet loss: masked end-point error (pixels) over the observation's cloth pixels. The
  validation figure `flow_error_mm` is the same error in mm on the table plane.
- Augmentation (FFN): one random rotation (+-5 deg) and translation (+-5 px at FFN's 2.7 mm/px)
  of the whole scene, obs and goal together, about the image centre.
- PickNet: FFN's permutation-min BCE against Gaussian labels on the (S/4)^2 cell grid (the same
  `pick_loss_permutation_min` as 3DPickNet, on cell centres), trained on FlowNet's predicted
  flow by default.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ffan_jax.baselines.ffn.models import CELL, cell_centres, flow_channels, gaussian_image
from ffan_jax.baselines.ffn.raster import (
    ImageCamera,
    camera_for,
    cloth_spacing,
    grid_triangles,
    project,
    rasterize,
)
from ffan_jax.checkpoints import Stage, one_model, pick_pair, register_stage
from ffan_jax.data.procedural import procedural_config
from ffan_jax.errors import InputError
from ffan_jax.geometry import map_xy, rotation_2d
from ffan_jax.train.batches import procedural_mix
from ffan_jax.train.losses import pick_accuracies, pick_loss_permutation_min
from ffan_jax.train.parallel import data_parallel_grads, make_sgd_step
from ffan_jax.train.stages import StageContext, StageSteps, register_steps

__all__ = [
    "ffn_images",
    "make_ffn_flownet_fns",
    "make_ffn_picknet_fns",
    "masked_epe",
    "pick_cells",
]


def ffn_images(cam: ImageCamera, grid: int, spacing: float, obs, goal):
    """One sample: obs, goal (N, 3) -> obs depth (S, S), goal depth (S, S), pixel flow (S, S, 2).

    The flow is zero off the observed cloth."""
    tri = grid_triangles(grid)
    uv_o, _ = project(cam, obs)
    uv_g, _ = project(cam, goal)
    d_obs, flow = rasterize(cam, obs, tri, uv_g - uv_o, spacing=spacing)
    d_goal, _ = rasterize(cam, goal, tri, spacing=spacing)
    return d_obs, d_goal, flow


def masked_epe(pred, flow, obs_depth, mask):
    """Mean end-point error (px) over cloth pixels, averaged over valid samples.

    pred, flow (B, S, S, 2); obs_depth (B, S, S); mask (B,)."""
    m = (obs_depth > 0).astype(pred.dtype)
    per = jnp.sum(m * jnp.linalg.norm(pred - flow, axis=-1), (1, 2)) / jnp.maximum(
        jnp.sum(m, (1, 2)), 1.0
    )
    return jnp.sum(per * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def pick_cells(cam: ImageCamera, obs, pick_vertex):
    """Ground-truth pick cells: obs (B, N, 3), pick_vertex (B, 2) -> (B, 2) cell ids (-1 off)."""
    b = jnp.arange(obs.shape[0])[:, None]
    uv, _ = project(cam, obs[b, jnp.clip(pick_vertex, 0)])  # (B, 2, 2)
    n = cam.size // CELL
    ij = jnp.clip(jnp.floor(uv / CELL).astype(jnp.int32), 0, n - 1)
    return jnp.where(pick_vertex >= 0, ij[..., 1] * n + ij[..., 0], -1)


def _scene_augment(key, obs, goal, max_angle_deg: float, max_translation: float):
    """The same random rotation about z (through the origin) and translation for both clouds."""
    k1, k2 = jax.random.split(key)
    th = jnp.deg2rad(jax.random.uniform(k1, (), minval=-max_angle_deg, maxval=max_angle_deg))
    t = jax.random.uniform(k2, (2,), minval=-max_translation, maxval=max_translation)
    rot, origin = rotation_2d(th), jnp.zeros(2)
    return map_xy(obs, rot, origin, t), map_xy(goal, rot, origin, t)


def _batch_images(cam, grid, spacing, obs, goal, keys, aug: dict | None):
    if aug is not None and keys is not None:
        obs, goal = jax.vmap(
            lambda k, o, g: _scene_augment(k, o, g, aug["max_angle_deg"], aug["max_translation"])
        )(keys, obs, goal)
    d_obs, d_goal, flow = jax.vmap(lambda o, g: ffn_images(cam, grid, spacing, o, g))(obs, goal)
    return obs, d_obs, d_goal, flow


def make_ffn_flownet_fns(graphdef, tx, cfg: dict, grid: int, spacing: float, mesh=None, mix=None):
    """(step, evaluate) for the FFN FlowNet stage; the same signatures as FFAN's steps.

    mix(batch, keys) -> batch, in training only: e.g. the trainer's procedural mixture
    (ffn_flownet.procedural), whose clouds are then rasterised like the dataset's."""
    scfg = cfg["ffn_flownet"]
    cam = camera_for(cfg)

    def loss_fn(params, graph, batch, keys, aug=scfg["augment"], mix=mix):
        del graph
        if mix is not None:
            batch = mix(batch, keys)
        _, d_obs, d_goal, flow = _batch_images(
            cam, grid, spacing, batch["obs"], batch["goal"], keys, aug
        )
        pred = nnx.merge(graphdef, params)(d_obs, d_goal, cam.height)
        epe = masked_epe(pred, flow, d_obs, batch["mask"])
        return epe, {"loss": epe, "flow_error_mm": 1000.0 * cam.pixel_size * epe}

    step = make_sgd_step(data_parallel_grads(loss_fn, mesh), tx)

    @jax.jit
    def evaluate(params, graph, batch, key):
        del key  # validation on the unaugmented pairs
        return loss_fn(params, graph, batch, None, aug=None, mix=None)[1]

    return step, evaluate


def make_ffn_picknet_fns(graphdef, tx, cfg: dict, grid: int, spacing: float, flow_fn, mesh=None):
    """(step, evaluate) for the FFN PickNet stage. flow_fn(obs_depth, goal_depth) -> pixel flow
    (frozen FlowNet), or None to train on the ground-truth flow."""
    pcfg = cfg["ffn_picknet"]
    cam = camera_for(cfg)
    cells = cell_centres(cam.size)
    sig = pcfg["gaussian_sigma_px"]

    def forward(params, batch):
        nets = nnx.merge(graphdef, params)
        obs, d_obs, d_goal, flow = _batch_images(
            cam, grid, spacing, batch["obs"], batch["goal"], None, None
        )
        if flow_fn is not None:
            flow = jax.lax.stop_gradient(flow_fn(d_obs, d_goal))
        x = flow_channels(flow * (d_obs > 0)[..., None], cam.size)  # (B, S, S, 2), cloth only
        pv = pick_cells(cam, obs, batch["pick_vertex"])  # (B, 2)
        b = jnp.arange(obs.shape[0])
        uv_pick, _ = project(cam, obs[b[:, None], jnp.clip(batch["pick_vertex"], 0)])  # (B, 2, 2)
        l1 = nets["picknet1"].logits(x)
        l2a = nets["picknet2"].logits(
            jnp.concatenate([x, gaussian_image(cam.size, uv_pick[:, 0], sig)], -1)
        )
        l2b = nets["picknet2"].logits(
            jnp.concatenate([x, gaussian_image(cam.size, uv_pick[:, 1], sig)], -1)
        )
        return nets, x, l1, l2a, l2b, pv, uv_pick

    def loss_fn(params, batch):
        _, _, l1, l2a, l2b, pv, _ = forward(params, batch)
        centres = jnp.broadcast_to(cells, (l1.shape[0], *cells.shape))
        loss = pick_loss_permutation_min(
            l1, l2a, l2b, centres, pv, batch["arms"], batch["mask"],
            pcfg["label_sigma_px"], pcfg["pick_weight"],
        )  # fmt: skip
        return loss, {"loss": loss}

    step = make_sgd_step(
        data_parallel_grads(lambda params, graph, batch, keys: loss_fn(params, batch), mesh), tx
    )

    @jax.jit
    def evaluate(params, graph, batch, key):
        del graph, key
        loss, _ = loss_fn(params, batch)
        nets, x, l1, _, _, _, uv_pick = forward(params, batch)
        # Accuracy as for 3DPickNet: the chosen cell's centre within 2 cm of a true pick.
        px = 1000.0 * cam.pixel_size  # mm per pixel
        c1 = cells[jnp.argmax(l1, -1)][:, :2]  # (B, 2)
        l2 = nets["picknet2"].logits(jnp.concatenate([x, gaussian_image(cam.size, c1, sig)], -1))
        c2 = cells[jnp.argmax(l2, -1)][:, :2]
        acc1, acc2 = pick_accuracies(  # in mm on the table
            uv_pick * px, batch["arms"], batch["mask"], c1 * px, c2 * px, 20.0
        )
        return {"loss": loss, "pick1_accuracy": acc1, "pick2_accuracy": acc2}

    return step, evaluate


# ---------------------------------------------------------------------------- the stages
def _check_picknet(scfg: dict) -> None:
    if scfg.get("procedural"):
        raise InputError(
            "ffn_picknet.procedural is not supported: procedural pick samples train FFAN's "
            "PickNet (picknet.procedural) only"
        )


def _flownet_steps(ctx: StageContext):
    mix = None
    if ctx.flat is not None:  # the same procedural folds as FFAN's, rasterised in the step
        pcfg = procedural_config(ctx.cfg[ctx.stage]["procedural"].get("generator"))
        mix = lambda b, k: procedural_mix(b, k, ctx.flat, ctx.grid, pcfg)  # noqa: E731
    spacing = cloth_spacing(ctx.grid)
    return make_ffn_flownet_fns(ctx.graphdef, ctx.tx, ctx.cfg, ctx.grid, spacing, ctx.mesh, mix)


def _picknet_steps(ctx: StageContext):
    flow_fn = None
    if ctx.flownet is not None:
        fgd, fparams = nnx.split(ctx.flownet)
        h = camera_for(ctx.cfg).height
        flow_fn = lambda do, dg: nnx.merge(fgd, fparams)(do, dg, h)  # noqa: E731
    spacing = cloth_spacing(ctx.grid)
    return make_ffn_picknet_fns(ctx.graphdef, ctx.tx, ctx.cfg, ctx.grid, spacing, flow_fn, ctx.mesh)


register_stage(Stage("ffn_flownet", one_model("ffn_flownet", "ffn_flownet")))
register_stage(Stage("ffn_picknet", pick_pair("ffn_", "ffn_picknet"), flow_stage="ffn_flownet"))
register_steps("ffn_flownet", StageSteps(_flownet_steps))
register_steps("ffn_picknet", StageSteps(_picknet_steps, check=_check_picknet))
