"""The FFAN policy on camera clouds (issue 17, in progress): the paper's pipeline with no mesh.

policy(params, obs, obs_mask, goal, goal_mask, key) -> `Action`, pure and jit-safe:

1. each cloud gets its own k-nearest-neighbour graph (`ffan_jax.models.graphs`), built once;
2. iterative flow (Alg. 1) from the observed points to the goal cloud, FlowNet taking the goal
   on its own graph (so the goal's size and point order are free);
3. with `cfg.align`, RANSAC on the real observed points and their flow (`ransac_align`'s mask)
   gives T with goal ~ T obs, and the goal cloud is moved by T^-1 onto the observation;
4. iterative flow again, to the aligned goal;
5. PickNet1 and PickNet2 on the observed cloud's graph (padded points never win), picks are
   observed points, and place = pick + flow.

The mesh policy's refinements (rotation search, shape rounds, symmetry averaging, the identity
check) are not here yet: `cfg` must leave them at their defaults.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
from flax import nnx

from ffan_jax.align.ransac import ransac_align
from ffan_jax.errors import InputError
from ffan_jax.geometry import check_clouds
from ffan_jax.models.graphs import batch_neighbour_graph
from ffan_jax.models.picknet import picknet1_features, picknet2_features
from ffan_jax.policy import Action, make_action
from ffan_jax.policy.alignment import iterative_flow
from ffan_jax.policy.config import PolicyConfig

__all__ = ["make_camera_policy"]

_MESH_ONLY = (
    "first_pass",
    "shape_rounds",
    "turns",
    "flow_average",
    "pick_average",
    "keep_identity",
)


def make_camera_policy(graphdefs: dict, cfg: PolicyConfig = PolicyConfig(), k: int = 8) -> Callable:
    """graphdefs: {"flownet", "picknet"} NNX graph definitions; k: neighbours per point."""
    default = PolicyConfig()
    changed = [f for f in _MESH_ONLY if getattr(cfg, f) != getattr(default, f)]
    if changed:
        raise InputError(f"the camera policy has no {changed} yet (docs/camera.md)")
    fgd, pgd = graphdefs["flownet"], graphdefs["picknet"]

    def policy(params, obs, obs_mask, goal, goal_mask, key) -> Action:
        check_clouds(3, obs=obs)
        check_clouds(3, goal=goal)
        if jnp.shape(obs_mask) != jnp.shape(obs)[:1] or jnp.shape(goal_mask) != jnp.shape(goal)[:1]:
            raise InputError(
                f"masks must be (N_o,) and (N_g,), got {jnp.shape(obs_mask)} and "
                f"{jnp.shape(goal_mask)} for clouds {jnp.shape(obs)} and {jnp.shape(goal)}"
            )
        obs, goal = jnp.asarray(obs, jnp.float32), jnp.asarray(goal, jnp.float32)
        om, gm = jnp.asarray(obs_mask, bool), jnp.asarray(goal_mask, bool)
        flownet = nnx.merge(fgd, params["flownet"])
        picknets = nnx.merge(pgd, params["picknet"])
        go = batch_neighbour_graph(obs[None], om[None], k)
        omf = om[None].astype(jnp.float32)

        def flow_to(goal_pts):
            gg = batch_neighbour_graph(goal_pts[None], gm[None], k)
            gmf = gm[None].astype(jnp.float32)

            def fn(o, g):
                return flownet(go, o[None], g[None], omf, gg, gmf)[0]

            return fn

        n = jnp.sum(om).astype(jnp.int32)
        if cfg.align:
            first = iterative_flow(flow_to(goal), obs, goal, cfg.iterations)
            res = ransac_align(obs, first, key, cfg.ransac, mask=om)
            rot, trans, inl = res.rotation, res.translation, res.score
            goal_aligned = (goal - trans) @ rot  # row-wise R^T (g - t)
        else:
            rot, trans, inl = jnp.eye(3), jnp.zeros(3), n
            goal_aligned = goal
        flow = iterative_flow(flow_to(goal_aligned), obs, goal_aligned, cfg.iterations)
        flow = jnp.where(om[:, None], flow, 0.0)
        l1 = picknets["picknet1"].logits(go, picknet1_features(obs[None], flow[None]), omf)[0]
        v1 = jnp.argmax(l1)
        f2 = picknet2_features(obs[None], flow[None], obs[v1][None], cfg.gaussian_sigma)
        v2 = jnp.argmax(picknets["picknet2"].logits(go, f2, omf)[0])
        verts = jnp.stack([v1, v2]).astype(jnp.int32)
        pick = obs[verts]
        place = pick + flow[verts]
        long_enough = jnp.linalg.norm(flow[verts, :2], axis=-1) >= cfg.min_action
        apart = (jnp.linalg.norm(pick[0, :2] - pick[1, :2]) >= cfg.min_pick_separation) & (v1 != v2)
        arms = long_enough & jnp.array([True, True]).at[1].set(apart)
        return make_action(pick, place, verts, arms, flow, rot, trans, inl)

    return policy
