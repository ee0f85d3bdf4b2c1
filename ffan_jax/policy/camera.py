"""The FFAN policy on camera clouds (issue 17): the paper's pipeline with no mesh.

policy(params, obs, obs_mask, goal, goal_mask, key) -> `Action`, pure and jit-safe:

1. each cloud gets its own k-nearest-neighbour graph (`ffan_jax.models.graphs`), built once (a
   rigid motion of a cloud keeps its graph, so the aligned goal reuses the goal's);
2. with `cfg.align`, the goal's pose relative to the observation: `first_pass="flow"` (the
   paper) is iterative flow (Alg. 1) from the observed points to the goal cloud, FlowNet taking
   the goal on its own graph (so the goal's size and point order are free), and RANSAC on the
   real observed points and their flow (`ransac_align`'s mask); `first_pass="search"` is the
   mesh policy's `rotation_search` on the clouds (masked) with its `search_refine`
   re-estimates, both on `search_points` points of each cloud drawn at random (all: None) to
   keep the call short (a FlowNet trained on thinned clouds, `camera.min_points`, is made for
   it). Either gives T with goal ~ T obs; `cfg.shape_rounds` then refine it as the mesh
   policy's do (`shape_rounds`: the predicted shape's top layer registered to the aligned goal
   cloud, by the main FlowNet on all points), `fit_turns` try T composed with turns of the
   observation about its centroid and keep the one the main FlowNet explains best
   (`best_turned_fit`), and the goal cloud is moved by T^-1 onto the observation;
3. iterative flow again, to the aligned goal;
4. PickNet1 and PickNet2 on the observed cloud's graph (padded points never win), picks are
   observed points, and place = pick + flow; with `pick_reach` each pick moves out to the
   cloth's edge (`reach_out`), and with `place_fit` its place is set in the plane by the rigid
   motion fitted to its neighbours' flow (`rigid_place`).

With `cfg.keep_identity` the goal as given is kept when it explains the predicted shape at least
as well as the aligned goal (the mesh policy's identity check, on the full clouds by the main
FlowNet, also when the first pass ran on a subsample), each distance within half the goal
cloud's spacing counting as none (`_tolerance`). The
second pass and the picks may be averaged over the scene's maps (`flow_average`,
`pick_average`, `pick_combine`) as in the mesh policy. The shape rounds' static weighting and
guard, turns and the identity tolerance are mesh-only: `cfg` must leave them at their
defaults.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import nnx

from ffan_jax.align.ransac import ransac_align
from ffan_jax.align.shape import chamfer_distance, cloud_spacing, shape_align_in_plane, top_layer
from ffan_jax.errors import InputError
from ffan_jax.geometry import check_clouds, fit_rigid, rotation_z
from ffan_jax.models.graphs import batch_neighbour_graph
from ffan_jax.models.picknet import picknet1_features, picknet2_features
from ffan_jax.policy import Action, make_action
from ffan_jax.policy.alignment import (
    identity_check,
    iterative_flow,
    masked_stats,
    rotation_search,
)
from ffan_jax.policy.config import FLOW_AVERAGES, PolicyConfig
from ffan_jax.policy.maps import flow_averaged, map_averaged, map_best_picks

__all__ = ["best_turned_fit", "make_camera_policy", "reach_out", "rigid_place", "shape_rounds"]

_MESH_ONLY = (
    "shape_static",
    "shape_guard",
    "turns",
    "identity_tolerance",
)


def _subsample(points, mask, count: int, key):
    """`count` of the real points of a padded cloud, drawn at random: (points, mask), the mask
    False where the cloud has fewer."""
    score = jnp.where(mask, jax.random.uniform(key, mask.shape), -1.0)
    _, idx = jax.lax.top_k(score, count)
    return points[idx], mask[idx]


def make_camera_policy(
    graphdefs: dict,
    cfg: PolicyConfig = PolicyConfig(),
    k: int = 8,
    search_points: int | None = None,
    fit_turns: int = 1,
    pick_reach: float = 0.0,
    place_fit: int = 0,
) -> Callable:
    """graphdefs: {"flownet", "picknet"} NNX graph definitions, and optionally
    "align_flownet", the first pass's FlowNet (the search's candidates and refinements; params
    then has it too), and "final_flownet", the second pass's (the flow to the aligned goal that
    the picks and places come from; the alignment's shape rounds, turned fits and identity
    check still read "flownet"); k: neighbours per point; search_points: the points per cloud of
    `first_pass="search"`'s candidates and refinements (None: all; the identity check always
    runs on the full clouds);
    fit_turns: > 1, the fit is also tried composed with that many evenly spaced turns of the
    observation about its centroid, the best kept (`best_turned_fit`); pick_reach: > 0, each
    pick on the cloud's outline moves out towards the cloth's edge, its place by the flow
    extrapolated there (`reach_out`); place_fit: > 0, each place (in the plane) is where the
    rigid motion fitted to the flow of the pick's `place_fit` nearest observed points takes
    the pick (`rigid_place`), not pick + its own flow."""
    default = PolicyConfig()
    changed = [f for f in _MESH_ONLY if getattr(cfg, f) != getattr(default, f)]
    if changed:
        raise InputError(f"the camera policy has no {changed} (docs/camera.md)")
    if cfg.first_pass == "search" and cfg.search_score not in ("inliers", "shape-chamfer"):
        raise InputError(
            f"the camera policy's search scores by 'inliers' or 'shape-chamfer', not "
            f"{cfg.search_score!r}"
        )
    if search_points is not None and search_points <= k:
        raise InputError(f"search_points must exceed k = {k}, got {search_points}")
    if fit_turns < 1:
        raise InputError(f"fit_turns must be >= 1, got {fit_turns}")
    if not 0.0 <= pick_reach <= 2.0:
        raise InputError(f"pick_reach must be in [0, 2], got {pick_reach}")
    bad_type = not isinstance(place_fit, int) or isinstance(place_fit, bool)
    if bad_type or place_fit < 0 or 0 < place_fit < 3:
        raise InputError(f"place_fit must be 0 (off) or at least 3 points, got {place_fit}")
    fgd, pgd = graphdefs["flownet"], graphdefs["picknet"]
    agd = graphdefs.get("align_flownet")
    fngd = graphdefs.get("final_flownet")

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
        align_net = flownet if agd is None else nnx.merge(agd, params["align_flownet"])
        final_net = flownet if fngd is None else nnx.merge(fngd, params["final_flownet"])
        picknets = nnx.merge(pgd, params["picknet"])
        go = batch_neighbour_graph(obs[None], om[None], k)
        gg = batch_neighbour_graph(goal[None], gm[None], k)
        omf = om[None].astype(jnp.float32)

        def flow_fn(obs_graph, obs_m, goal_graph, goal_m, net=flownet):
            o_m, g_m = obs_m[None].astype(jnp.float32), goal_m[None].astype(jnp.float32)

            def fn(o, g):  # the goal moved rigidly keeps its graph
                return net(obs_graph, o[None], g[None], o_m, goal_graph, g_m)[0]

            return fn

        full = flow_fn(go, om, gg, gm)
        first_full = flow_fn(go, om, gg, gm, align_net)  # the first pass's
        n = jnp.sum(om).astype(jnp.int32)
        if cfg.flow == "gt":  # the oracle: the goal is obs + the exact flow, point for point
            if goal.shape != obs.shape:
                raise InputError(
                    f"flow='gt' takes the goal as obs + flow, index-matched: the goal must be "
                    f"{obs.shape}, got {goal.shape}"
                )
            flow = jnp.where(om[:, None], goal - obs, 0.0)
            return _act(
                picknets,
                go,
                omf,
                obs,
                om,
                flow,
                cfg,
                jnp.eye(3),
                jnp.zeros(3),
                n,
                pick_reach,
                place_fit,
            )
        # The first pass's clouds: `search_points` of each cloud's points at random (on their own
        # graphs), or the full clouds on their graphs.
        sub, so, som, sg, sgm = first_full, obs, om, goal, gm
        search = cfg.align and cfg.first_pass == "search"
        if search and search_points is not None and search_points < max(len(obs), len(goal)):
            n_o, n_g = (min(search_points, x.shape[0]) for x in (obs, goal))
            so, som = _subsample(obs, om, n_o, jax.random.fold_in(key, 11))
            sg, sgm = _subsample(goal, gm, n_g, jax.random.fold_in(key, 12))
            sub = flow_fn(
                batch_neighbour_graph(so[None], som[None], k),
                som,
                batch_neighbour_graph(sg[None], sgm[None], k),
                sgm,
                align_net,
            )
        if search:
            res = rotation_search(sub, so, sg, key, cfg, obs_mask=som, goal_mask=sgm)
            rot, trans, inl = res.rotation, res.translation, res.score
        elif cfg.align:
            first = iterative_flow(first_full, obs, goal, cfg.iterations)
            res = ransac_align(obs, first, key, cfg.ransac, mask=om)
            rot, trans, inl = res.rotation, res.translation, res.score
        else:
            rot, trans, inl = jnp.eye(3), jnp.zeros(3), n
        if cfg.align and cfg.shape_rounds:
            rot, trans = shape_rounds(full, obs, om, goal, gm, rot, trans, cfg)
        if cfg.align and fit_turns > 1:
            rot, trans = best_turned_fit(full, obs, om, goal, gm, rot, trans, fit_turns, cfg)
        goal_aligned = (goal - trans) @ rot  # row-wise R^T (g - t)
        if cfg.align and cfg.keep_identity:
            # The mesh policy's identity check (one pass to each goal), on the full clouds with
            # the main FlowNet, whatever the first pass ran on: on a subsample the tolerance of
            # half its spacing lets a turned goal pass as aligned (docs/camera.md, "The fast
            # first pass again").
            f_al = iterative_flow(full, obs, goal_aligned, cfg.iterations)
            keep, _ = identity_check(
                full, obs, goal, goal_aligned, f_al, cfg.iterations, om, gm, _tolerance(goal, gm)
            )
            goal_aligned = jnp.where(keep, goal, goal_aligned)
            rot = jnp.where(keep, jnp.eye(3), rot)
            trans = jnp.where(keep, jnp.zeros(3), trans)
            inl = jnp.where(keep, n, inl)  # as for no alignment
        # The second pass: the flow to the aligned goal, averaged over `cfg.flow_average`'s maps
        # of the scene about the observation's centroid (a cloud's neighbour graph is the same
        # under an isometry, so every map reuses both graphs).
        centre = masked_stats(obs[:, :2], om)[0]
        maps = FLOW_AVERAGES[cfg.flow_average]

        final = flow_fn(go, om, gg, gm, final_net)

        def second(o, g):
            return iterative_flow(final, o, g, cfg.iterations)

        flow = flow_averaged(second, obs, goal_aligned, maps, centre)
        flow = jnp.where(om[:, None], flow, 0.0)
        return _act(picknets, go, omf, obs, om, flow, cfg, rot, trans, inl, pick_reach, place_fit)

    return policy


# m: a predicted point counts as hidden under a layer this much higher (a layer of the cloth
# lies about two contact radii, 4 mm, above the one below it).
_LAYER_HEIGHT = 0.003


def shape_rounds(flow_fn, obs, obs_mask, goal, goal_mask, rot, trans, cfg: PolicyConfig):
    """The mesh policy's shape rounds on clouds: `cfg.shape_rounds` times, the flow to the goal
    aligned so far by (rot, trans) (goal ~ rot obs + trans), then the predicted shape obs + flow
    registered in the plane to that aligned goal (`shape_align_in_plane` over both clouds' real
    points, `cfg.shape_max_deg` and `cfg.shape_sigma`), and its turn composed into the fit,
    about the aligned goal's centroid (the translation stays the first pass's). A camera goal
    shows only its top layer, so only the predicted shape's top layer takes part (`top_layer`,
    within `cfg.shape_sigma` in the plane): with its hidden layers the predicted shape's centroid
    would not be the goal cloud's. Returns (rot, trans)."""
    for _ in range(cfg.shape_rounds):
        aligned = (goal - trans) @ rot  # row-wise R^T (g - t)
        pred = obs + iterative_flow(flow_fn, obs, aligned, cfg.iterations)
        seen = top_layer(pred, obs_mask, cfg.shape_sigma, _LAYER_HEIGHT)
        r_r, _ = shape_align_in_plane(
            pred,
            aligned,
            max_deg=cfg.shape_max_deg,
            sigma=cfg.shape_sigma,
            src_mask=seen,
            dst_mask=goal_mask,
            grid=cfg.shape_grid,
        )
        # The turn alone, about the aligned goal's centroid ca (aligned <- r_r^T (aligned - ca)
        # + ca): the shapes' centroids would move the goal onto the predicted shape, which a
        # FlowNet that under-folds pulls towards the middle of the cloth, round after round.
        ca = jnp.zeros(3).at[:2].set(masked_stats(aligned[:, :2], goal_mask)[0])
        rot, trans = rot @ r_r, trans + rot @ (ca - r_r @ ca)
    return rot, trans


def _tolerance(goal, goal_mask):
    """The Chamfer tolerance of the camera policy's comparisons: half the goal cloud's spacing.
    A goal cloud turned off the camera's pixel lattice lies up to half a spacing from a
    predicted shape on it even where the shape is right; without the tolerance the goal as
    given, on the lattice, would win every comparison (docs/camera.md, "Shape rounds and turned
    fits")."""
    return 0.5 * cloud_spacing(goal, goal_mask)


def best_turned_fit(flow_fn, obs, obs_mask, goal, goal_mask, rot, trans, turns: int, cfg):
    """Of the fit (rot, trans) (goal ~ rot obs + trans) and the fits composed with the
    observation turned about its centroid c by each of `turns` evenly spaced angles (goal ~ rot
    (Q (obs - c) + c) + trans), the one whose predicted shape obs + flow lies closest to its
    aligned goal (Chamfer, the main FlowNet's flow: one pass each). A flat
    square cloth looks the same after a quarter turn, so every such fit folds it as well, but
    the FlowNet, which reads absolute positions, is not equivariant and explains a goal best in
    some orientations (docs/camera.md, "Shape rounds and turned fits"); on a cloth with no such
    symmetry the turned fits explain the goal worse and are not kept. Returns (rot, trans)."""
    c = jnp.zeros(3).at[:2].set(masked_stats(obs[:, :2], obs_mask)[0])

    def one(angle):
        q = rotation_z(angle).astype(obs.dtype)
        r, t = rot @ q, trans + rot @ (c - q @ c)
        aligned = (goal - t) @ r
        f = iterative_flow(flow_fn, obs, aligned, cfg.iterations)
        return chamfer_distance(obs + f, aligned, obs_mask, goal_mask), r, t

    angles = 2.0 * jnp.pi * jnp.arange(turns) / turns
    score, rots, ts = jax.lax.map(one, angles)
    best = jnp.argmin(score)
    return rots[best], ts[best]


def _act(
    picknets, go, omf, obs, om, flow, cfg: PolicyConfig, rot, trans, inl, reach, place_fit
) -> Action:
    """Both PickNets on the observed cloud's graph `go` (averaged over `cfg.pick_average`'s
    maps), the picks observed points (moved out by `reach_out` when `reach` > 0), place = pick
    + flow, or with `place_fit` > 0 the place in the plane where the rigid motion of its
    neighbours' flow takes the pick (`rigid_place`)."""
    centre = masked_stats(obs[:, :2], om)[0]

    def logits1(o, f, _):
        return picknets["picknet1"].logits(go, picknet1_features(o[None], f[None]), omf)[0]

    def logits2(o, f, p1):
        f2 = picknet2_features(o[None], f[None], p1[None], cfg.gaussian_sigma)
        return picknets["picknet2"].logits(go, f2, omf)[0]

    pick_maps = FLOW_AVERAGES[cfg.pick_average]
    if cfg.pick_combine == "best":
        v1, v2 = map_best_picks(logits1, logits2, obs, flow, pick_maps, centre)
    else:
        mapped = [map_averaged(fn, obs, pick_maps, centre) for fn in (logits1, logits2)]
        v1 = jnp.argmax(mapped[0](flow))
        v2 = jnp.argmax(mapped[1](flow, obs[v1]))
    verts = jnp.stack([v1, v2]).astype(jnp.int32)
    pick, pick_flow = obs[verts], flow[verts]
    if reach > 0.0:
        pick, pick_flow = jax.vmap(lambda p: reach_out(p, obs, om, flow, reach))(pick)
    if place_fit > 0:  # in the plane; the height stays the pick's own flow's (`rigid_place`)
        fitted = jax.vmap(lambda p: rigid_place(p, obs, om, flow, place_fit))(pick)
        pick_flow = pick_flow.at[:, :2].set(fitted[:, :2] - pick[:, :2])
    place = pick + pick_flow
    long_enough = jnp.linalg.norm(pick_flow[:, :2], axis=-1) >= cfg.min_action
    apart = (jnp.linalg.norm(pick[0, :2] - pick[1, :2]) >= cfg.min_pick_separation) & (v1 != v2)
    arms = long_enough & jnp.array([True, True]).at[1].set(apart)
    return make_action(pick, place, verts, arms, flow, rot, trans, inl)


# The observed points around a pick that `reach_out` fits the flow's gradient on.
_REACH_NEIGHBOURS = 8


def reach_out(point, obs, obs_mask, flow, reach: float):
    """A pick `point` (3,) of the padded cloud `obs` moved out towards the cloth's edge, and the
    flow there: (point', flow').

    A camera sees the cloth as points at its pixels' centres, so its outline lies inside the
    cloth's edge, by up to half a pixel at a side and more at a corner, where a gripper should
    take the cloth. The pick's nearest real points lie on one side of an outline point and all
    round an inner one, so the pick's offset from their centroid (in the plane) points out of
    the cloud and is about zero inside it: the pick moves by `reach` times that offset. Its flow
    is extrapolated to the new point by the flow's gradient, fitted by least squares on those
    neighbours (exact where the flow is affine, as over a fold's flap)."""
    d = jnp.where(obs_mask, jnp.sum((obs[:, :2] - point[:2]) ** 2, -1), jnp.inf)
    _, idx = jax.lax.top_k(-d, _REACH_NEIGHBOURS + 1)  # the point itself and its neighbours
    real = jnp.isfinite(d[idx])
    nb, nb_flow = obs[idx], flow[idx]
    w = real.astype(point.dtype)
    centre = jnp.sum(w[:, None] * nb[:, :2], 0) / jnp.maximum(jnp.sum(w), 1.0)
    step = reach * (point[:2] - centre)
    here = jnp.argmin(d[idx])  # the pick's own row (0: it is an observed point)
    dx = (nb[:, :2] - nb[here, :2]) * w[:, None]
    df = (nb_flow - nb_flow[here]) * w[:, None]
    # Ridge-regularised by a (1 mm)^2 floor so that a line of points gives a finite gradient.
    grad = jnp.linalg.solve(dx.T @ dx + 1e-6 * jnp.eye(2, dtype=dx.dtype), dx.T @ df)  # (2, 3)
    moved = point.at[:2].add(step)
    return moved, nb_flow[here] + step @ grad


def rigid_place(point, obs, obs_mask, flow, count: int):
    """Where the rigid motion that best explains the flow of the `count` real observed points
    nearest `point` (in the plane) takes it: (3,).

    A fold moves each part of the cloth nearly rigidly (a flap turns over about its fold line),
    and the camera FlowNet's flow falls short most at the cloud's outline, where the picks are
    (docs/camera.md). The motion fitted to the pick's neighbourhood, whose inner points' flow
    is better, corrects the outline point's flow and carries it out to a pick moved past the
    outline (`reach_out`). It is the weighted Kabsch fit (`ffan_jax.geometry.fit_rigid`) of the
    neighbours to their flowed positions, weighted by a Gaussian of their distance with half
    the farthest one's as its spread, so that the nearest weigh most and a neighbourhood that
    reaches across a fold line counts the far side little. With fewer real points than `count`
    the padded ones weigh nothing.

    The policy takes only the place's position in the plane from it: the neighbours lie nearly
    flat, so the fit pins their tilt down poorly, and at a pick moved out past them
    (`reach_out`) a small tilt puts the place centimetres off in height."""
    d = jnp.where(obs_mask, jnp.sum((obs[:, :2] - point[:2]) ** 2, -1), jnp.inf)
    neg, idx = jax.lax.top_k(-d, min(count, obs.shape[0]))  # a smaller padded cloud: all of it
    real = jnp.isfinite(neg)
    dist = jnp.sqrt(jnp.where(real, -neg, 0.0))
    spread = 0.5 * jnp.maximum(jnp.max(dist), 1e-6)
    w = jnp.where(real, jnp.exp(-0.5 * (dist / spread) ** 2), 0.0)
    rot, trans = fit_rigid(obs[idx], obs[idx] + flow[idx], w)
    return rot @ point + trans
