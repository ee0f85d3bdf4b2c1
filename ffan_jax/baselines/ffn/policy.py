"""The FabricFlowNet (FFN) baseline policy, as one pure jit- and vmap-safe function.

policy(params, obs, goal, graph, key) -> `ffan_jax.policy.Action`, the same signature as the
FFAN policy, so `ffan eval --method ffn` runs it through the same evaluation code:

1. render top-down depth images of the observed and goal cloth (`ffan_jax.baselines.ffn.raster`,
   the simulator's top camera model);
2. FlowNet: per-pixel 2D flow from the observation image to the goal image;
3. PickNet1 on the flow (cloth pixels only): pick 1 = the argmax cell's centre, snapped to the
   nearest cloth pixel; PickNet2 on the flow plus a Gaussian at pick 1 gives pick 2 the same way;
4. place_k = pick_k + flow at the pick pixel;
5. picks deproject with their pixel's depth, places onto the table plane.

FFN's single-arm rules apply as in FFAN: an arm moving less than `min_action` is dropped, and
arm 2 is dropped when the picks are closer than `min_pick_separation`. There is no alignment:
FFN has none, so `rotation` is the identity. `graph` is unused (kept for the shared signature).

`load_ffn_policy` loads it from a checkpoint directory; it is registered as the method "ffn"
of `ffan_jax.checkpoints.load_policy`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable

import jax.numpy as jnp
from flax import nnx

from ffan_jax.baselines.ffn.models import cell_centres, flow_channels, gaussian_image
from ffan_jax.baselines.ffn.raster import (
    ImageCamera,
    camera_for,
    cloth_spacing,
    deproject,
    grid_triangles,
    project,
    rasterize,
)
from ffan_jax.checkpoints import load_flow_and_picks, register_method
from ffan_jax.errors import InputError, MissingFileError
from ffan_jax.geometry import check_clouds
from ffan_jax.policy import Action, make_action

__all__ = ["FFNPolicyConfig", "load_ffn_policy", "make_ffn_policy"]


@dataclasses.dataclass(frozen=True)
class FFNPolicyConfig:
    camera: ImageCamera = ImageCamera()
    gaussian_sigma_px: float = 2.4  # PickNet2's channel at pick 1 (match the PickNet config)
    min_action: float = 0.027  # m, as FFAN's PolicyConfig
    min_pick_separation: float = 0.08  # m


def make_ffn_policy(graphdefs: dict, cfg: FFNPolicyConfig = FFNPolicyConfig()) -> Callable:
    """graphdefs: {"flownet", "picknet"} NNX graph definitions of the FFN stages."""
    fgd, pgd = graphdefs["flownet"], graphdefs["picknet"]
    cam = cfg.camera
    s = cam.size
    cells = cell_centres(s)[:, :2]  # (C, 2)
    c = jnp.arange(s) + 0.5
    pix_uv = jnp.stack(jnp.meshgrid(c, c, indexing="xy"), -1).reshape(-1, 2)  # (S*S, 2) (u, v)

    def policy(params, obs, goal, graph, key) -> Action:
        del graph, key
        check_clouds(3, obs=obs, goal=goal)
        n = obs.shape[0]
        grid = math.isqrt(n)
        if grid * grid != n:
            raise InputError(f"FFN renders a square cloth mesh; N={n} is not a square")
        tri, spacing = grid_triangles(grid), cloth_spacing(grid)
        obs = obs.astype(jnp.float32)
        goal = goal.astype(jnp.float32)
        d_obs, _ = rasterize(cam, obs, tri, spacing=spacing)
        d_goal, _ = rasterize(cam, goal, tri, spacing=spacing)
        flownet = nnx.merge(fgd, params["flownet"])
        picknets = nnx.merge(pgd, params["picknet"])
        flow = flownet(d_obs[None], d_goal[None], cam.height)[0]  # (S, S, 2) pixels
        cloth = d_obs.reshape(-1) > 0  # (S*S,)
        x = flow_channels(flow * (d_obs > 0)[..., None], s)[None]  # (1, S, S, 2)

        def snap(uv):  # nearest cloth pixel to a cell centre -> flat pixel id
            d2 = jnp.sum((pix_uv - uv) ** 2, -1)
            return jnp.argmin(jnp.where(cloth, d2, jnp.inf))

        q1 = snap(cells[jnp.argmax(picknets["picknet1"].logits(x)[0])])
        g = gaussian_image(s, pix_uv[q1][None], cfg.gaussian_sigma_px)
        l2 = picknets["picknet2"].logits(jnp.concatenate([x, g], -1))[0]
        q2 = snap(cells[jnp.argmax(l2)])
        q = jnp.stack([q1, q2])  # (2,)
        uv = pix_uv[q]  # (2, 2)
        pick = deproject(cam, uv, d_obs.reshape(-1)[q] + cam.radius)  # (2, 3)
        place_uv = uv + flow.reshape(-1, 2)[q]
        place = deproject(cam, place_uv, jnp.full((2,), cam.height))  # on the table
        verts = jnp.argmin(jnp.sum((obs[None, :, :] - pick[:, None, :]) ** 2, -1), axis=1).astype(
            jnp.int32
        )  # the vertex nearest each pick, for the record
        long_enough = jnp.linalg.norm(place[:, :2] - pick[:, :2], axis=-1) >= cfg.min_action
        apart = (jnp.linalg.norm(pick[0, :2] - pick[1, :2]) >= cfg.min_pick_separation) & (q1 != q2)
        arms = long_enough & jnp.array([True, True]).at[1].set(apart) & jnp.any(cloth)
        # Per-vertex flow on the table plane (pixel flow at each vertex's pixel), for the record.
        uv_v, _ = project(cam, obs)
        ij = jnp.clip(jnp.floor(uv_v).astype(jnp.int32), 0, s - 1)
        fv = flow[ij[:, 1], ij[:, 0]] * cam.pixel_size  # (N, 2) m
        flow3 = jnp.stack([fv[:, 0], -fv[:, 1], jnp.zeros(n)], -1)
        return make_action(pick, place, verts, arms, flow3, jnp.eye(3), jnp.zeros(3), jnp.int32(n))

    return policy


def load_ffn_policy(ckpt_dir: str, method: str = "ffn", **overrides):
    """The FFN baseline from CKPT/{ffn_flownet,ffn_picknet}, as (policy, params, info) like
    `ffan_jax.checkpoints.load_policy`; FFAN-only overrides are ignored."""
    if not os.path.isdir(os.path.join(ckpt_dir, "ffn_flownet")):
        raise MissingFileError(
            f"{ckpt_dir} holds no FFN checkpoint (missing ffn_flownet/); FFN checkpoints come "
            "from `ffan train --config ffn` (`make train-ffn`)"
        )
    flownet, fcfg, picknets, pcfg = load_flow_and_picks(ckpt_dir, "ffn_picknet")
    keep = {k: overrides[k] for k in ("min_action", "min_pick_separation") if k in overrides}
    cfg = FFNPolicyConfig(
        camera=camera_for(fcfg),
        gaussian_sigma_px=pcfg["ffn_picknet"]["gaussian_sigma_px"],
        **keep,
    )
    fgd, fparams = nnx.split(flownet)
    pgd, pparams = nnx.split(picknets)
    policy = make_ffn_policy({"flownet": fgd, "picknet": pgd}, cfg)
    info = {
        "ckpt": ckpt_dir,
        "method": method,
        "policy": dataclasses.asdict(cfg),
        "flownet_config": fcfg["ffn_flownet"]["model"],
        "picknet_config": pcfg["ffn_picknet"]["model"],
        "grid": fcfg["data"]["grid"],
    }
    return policy, {"flownet": fparams, "picknet": pparams}, info


# ffn: the FabricFlowNet baseline on depth images (its own checkpoint).
register_method("ffn", load_ffn_policy)
