"""The FFAN policy (paper sections III-B to III-D) as pure, jit- and vmap-safe functions.

`iterative_flow` is Alg. 1: K FlowNet passes, each from the observation transported by the flow
so far, summed. `make_policy` builds one function from (params, obs, goal, graph, key) to an
`Action`:

1. iterative flow from the observation to the goal;
2. RANSAC on that flow (or on the ground-truth flow, for "FFAN with GT correspondence") gives
   T with goal ~ T obs. With `first_pass="search"`, steps 1-2 are instead `rotation_search`:
   the flow and a RANSAC fit for the goal turned back by each of `search_angles` candidate
   angles, the fit with the most inliers kept and refined (for a FlowNet that is accurate near
   alignment but was not trained on large rotations). With `shape_rounds > 0` the fit is then
   refined by `shape_refine`: the predicted shape obs + flow registered to the goal aligned so
   far, without correspondences (`ffan_jax.align.shape`). A bundle with a second FlowNet
   (`align_flownet`, trained on near-aligned goals) runs it for this first pass, and its
   main FlowNet for everything else;
3. the goal is moved by T^-1 onto the observation ("virtual alignment");
4. iterative flow again, to the aligned goal;
5. PickNet1 picks p1 (argmax), PickNet2 picks p2 given a Gaussian at p1;
6. place_k = pick_k + flow at the pick node, in the observation's frame, where the cloth is.

FFN's single-arm rules apply: an arm whose action is shorter than `min_action` is dropped, and
arm 2 is dropped when the picks are closer than `min_pick_separation`.

The alignment is in-plane by default (rotation about the vertical axis plus a translation):
both clouds lie on the same table, and a full 3D fit on a nearly flat cloth is poorly
conditioned in tilt (measured in `ffan bench ransac`).

The package's modules: `config` (PolicyConfig), `alignment` (Alg. 1, the RANSAC fit, the
rotation search, shape rounds, the identity check), `maps` (symmetry averaging), and `camera`
(the pipeline on camera clouds with no mesh, in progress: docs/camera.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jraph
from flax import nnx

from ffan_jax.align.ransac import ransac_align
from ffan_jax.errors import InputError
from ffan_jax.geometry import check_clouds
from ffan_jax.models.picknet import picknet1_features, picknet2_features
from ffan_jax.policy.alignment import (
    SearchCandidates,
    alignment_shift,
    estimate_alignment,
    identity_check,
    iterative_flow,
    rotation_search,
    search_candidates,
    shape_refine,
)
from ffan_jax.policy.config import (
    FLOW_AVERAGES,
    PICK_COMBINES,
    SEARCH_PLACES,
    SEARCH_SCORES,
    PolicyConfig,
)
from ffan_jax.policy.maps import flow_averaged, map_averaged, map_best_picks, second_pass_maps

__all__ = [
    "FLOW_AVERAGES",
    "PICK_COMBINES",
    "SEARCH_PLACES",
    "SEARCH_SCORES",
    "Action",
    "PolicyConfig",
    "SearchCandidates",
    "alignment_shift",
    "estimate_alignment",
    "flow_averaged",
    "identity_check",
    "iterative_flow",
    "make_action",
    "make_policy",
    "map_averaged",
    "map_best_picks",
    "rotation_search",
    "search_candidates",
    "second_pass_maps",
    "shape_refine",
]


class Action(NamedTuple):
    pick: jax.Array  # (2, 3) pick points, NaN rows for an inactive arm
    place: jax.Array  # (2, 3) place points = pick + flow, NaN rows for an inactive arm
    pick_vertex: jax.Array  # (2,) int32 node ids, -1 for an inactive arm
    arms: jax.Array  # (2,) bool
    flow: jax.Array  # (N, 3) the flow to the aligned goal (step 4)
    rotation: jax.Array  # (3, 3) goal ~ rotation @ obs + translation (identity if not aligned)
    translation: jax.Array  # (3,)
    inliers: jax.Array  # () int32 RANSAC inlier count (N if not aligned)


def make_policy(graphdefs: dict, cfg: PolicyConfig = PolicyConfig()) -> Callable:
    """graphdefs: {"flownet", "picknet"} NNX graph definitions (from `nnx.split`), and
    optionally "align_flownet": a second 3DFlowNet for the alignment's first pass
    (`estimate_alignment`'s first_flow_fn); without it "flownet" does both.

    Returns policy(params, obs, goal, graph, key) -> Action for one scene: params with the same
    keys, NNX states; obs, goal (N, 3) with goal index-matched for "gt";
    graph the cloth's jraph.GraphsTuple for one cloud (N nodes). Jit it, or vmap it over
    (obs, goal, key) with params and graph shared.
    """
    fgd, pgd = graphdefs["flownet"], graphdefs["picknet"]
    agd = graphdefs.get("align_flownet")
    second_maps = second_pass_maps(cfg)
    pick_maps = second_pass_maps(cfg, cfg.pick_average)

    def policy(params, obs, goal, graph: jraph.GraphsTuple, key) -> Action:
        check_clouds(3, obs=obs, goal=goal)
        if (agd is None) != ("align_flownet" not in params):
            raise InputError("params and graphdefs must both have align_flownet, or neither")
        flownet = nnx.merge(fgd, params["flownet"])
        picknets = nnx.merge(pgd, params["picknet"])
        obs = jnp.asarray(obs, jnp.float32)
        goal = jnp.asarray(goal, jnp.float32)
        n = obs.shape[0]

        def flow_fn(o, g):
            return flownet(graph, o[None], g[None])[0]  # (N, 3)

        def second_flow_fn(o, g):  # the second pass's flow: averaged over cfg.turns and
            # cfg.flow_average's maps (each turn composed with each map)
            return flow_averaged(flow_fn, o, g, second_maps)

        first_flow_fn = None
        if agd is not None:
            align_net = nnx.merge(agd, params["align_flownet"])

            def first_flow_fn(o, g):
                return align_net(graph, o[None], g[None])[0]

        if cfg.flow == "gt":  # the oracle: no FlowNet, no alignment
            rot, trans, inl = jnp.eye(3), jnp.zeros(3), jnp.int32(n)
            goal_aligned = goal
        elif cfg.align:
            if cfg.correspondence == "gt":
                res = ransac_align(obs, goal - obs, key, cfg.ransac)
            else:
                res = estimate_alignment(flow_fn, obs, goal, key, cfg, first_flow_fn)
            rot, trans, inl = res.rotation, res.translation, res.score
            goal_aligned = (goal - trans) @ rot  # row-wise R^T (g - t)
            if cfg.identity_tolerance > 0:
                small = alignment_shift(goal, goal_aligned) <= cfg.identity_tolerance
                goal_aligned = jnp.where(small, goal, goal_aligned)
                rot = jnp.where(small, jnp.eye(3), rot)
                trans = jnp.where(small, jnp.zeros(3), trans)
                inl = jnp.where(small, jnp.int32(n), inl)  # as for no alignment
        else:
            rot, trans, inl = jnp.eye(3), jnp.zeros(3), jnp.int32(n)
            goal_aligned = goal
        if cfg.flow == "gt":
            flow = goal - obs
        else:
            flow = iterative_flow(second_flow_fn, obs, goal_aligned, cfg.iterations)  # (N, 3)
        # Either correspondence: FFAN-GT is this policy with the alignment's correspondence
        # replaced by the ground truth, so it gets the same check (docs/alignment.md).
        if cfg.flow != "gt" and cfg.align and cfg.keep_identity:
            keep, flow_id = identity_check(
                second_flow_fn, obs, goal, goal_aligned, flow, cfg.iterations
            )
            flow = jnp.where(keep, flow_id, flow)
            rot = jnp.where(keep, jnp.eye(3), rot)
            trans = jnp.where(keep, jnp.zeros(3), trans)
            inl = jnp.where(keep, jnp.int32(n), inl)  # as for no alignment

        def logits1(o, f, _):
            return picknets["picknet1"].logits(graph, picknet1_features(o[None], f[None]))[0]

        def logits2(o, f, p):
            f2 = picknet2_features(o[None], f[None], p[None], cfg.gaussian_sigma)
            return picknets["picknet2"].logits(graph, f2)[0]

        if cfg.pick_combine == "best":
            v1, v2 = map_best_picks(logits1, logits2, obs, flow, pick_maps)
        else:
            v1 = jnp.argmax(map_averaged(logits1, obs, pick_maps)(flow))
            v2 = jnp.argmax(map_averaged(logits2, obs, pick_maps)(flow, obs[v1]))

        verts = jnp.stack([v1, v2]).astype(jnp.int32)  # (2,)
        pick = obs[verts]  # (2, 3)
        place = pick + flow[verts]
        long_enough = jnp.linalg.norm(flow[verts, :2], axis=-1) >= cfg.min_action  # (2,)
        apart = (jnp.linalg.norm(pick[0, :2] - pick[1, :2]) >= cfg.min_pick_separation) & (v1 != v2)
        arms = long_enough & jnp.array([True, True]).at[1].set(apart)
        return make_action(pick, place, verts, arms, flow, rot, trans, inl)

    return policy


def make_action(pick, place, verts, arms, flow, rotation, translation, inliers) -> Action:
    """An `Action` with the rows of inactive arms set to NaN (vertex -1)."""
    nan = jnp.full((2, 3), jnp.nan)
    return Action(
        pick=jnp.where(arms[:, None], pick, nan),
        place=jnp.where(arms[:, None], place, nan),
        pick_vertex=jnp.where(arms, verts, -1),
        arms=arms,
        flow=flow,
        rotation=rotation,
        translation=translation,
        inliers=inliers,
    )
