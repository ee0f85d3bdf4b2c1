"""The policy's alignment (paper section III-C, Alg. 1): iterative flow, the RANSAC fit of the
goal's rigid motion from it, the rotation search and shape refinement of that fit, and the
identity check that keeps a goal as given when that explains it as well."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ffan_jax.align.ransac import ransac_align
from ffan_jax.align.shape import chamfer_distance, kernel_correlation, shape_align_in_plane
from ffan_jax.errors import InputError
from ffan_jax.geometry import rotate_xy
from ffan_jax.policy.config import FLOW_AVERAGES, PolicyConfig
from ffan_jax.policy.maps import flow_averaged

__all__ = [
    "SearchCandidates",
    "alignment_shift",
    "estimate_alignment",
    "identity_check",
    "iterative_flow",
    "masked_stats",
    "refine_alignment",
    "rotation_search",
    "search_candidates",
    "shape_refine",
]


def iterative_flow(
    flow_fn: Callable[[jax.Array, jax.Array], jax.Array],
    obs: jax.Array,
    goal: jax.Array,
    iterations: int = 3,
) -> jax.Array:
    """Alg. 1: f_bar = sum_k f_k, f_k = flow_fn(obs + f_1 + ... + f_{k-1}, goal).

    flow_fn(obs, goal) -> flow, all (..., N, 3); K = iterations >= 1 (static).
    """
    if iterations < 1:
        raise InputError(f"iterations must be >= 1, got {iterations}")

    def body(_, carry):
        c_hat, f_bar = carry
        f = flow_fn(c_hat, goal)
        return c_hat + f, f_bar + f

    _, f_bar = jax.lax.fori_loop(0, iterations, body, (obs, jnp.zeros_like(obs)))
    return f_bar


def masked_stats(x: jax.Array, mask: jax.Array | None):
    """(mean, min, max) over the rows of x (N, 2) where `mask` (N,) is True (all rows: None)."""
    if mask is None:
        return x.mean(0), x.min(0), x.max(0)
    m = jnp.asarray(mask, bool)[:, None]
    mean = jnp.sum(jnp.where(m, x, 0.0), 0) / jnp.maximum(jnp.sum(m), 1)
    return mean, jnp.min(jnp.where(m, x, jnp.inf), 0), jnp.max(jnp.where(m, x, -jnp.inf), 0)


def _placements(
    turned: jax.Array,
    obs: jax.Array,
    mode: str,
    turned_mask: jax.Array | None = None,
    obs_mask: jax.Array | None = None,
) -> jax.Array:
    """(P, 3) shifts s: the candidate goal is `turned - s`. "centroid": P = 1, the centroid on
    the observation's; "box": P = 2, that and the bounding boxes' centres together; "edges":
    P = 6, those and the box's low or high edge on the observation's, in x or in y (the other
    axis centred); "outline": P = 10, the centroid and the 9 bounding-box placements (per axis x
    and y: the low edges together, the centres, or the high edges). The masks, optional, name
    the real points of padded clouds."""
    mean_t, lo_t, hi_t = masked_stats(turned[:, :2], turned_mask)
    mean_o, lo_o, hi_o = masked_stats(obs[:, :2], obs_mask)
    rows = [mean_t - mean_o]
    per_axis = jnp.stack([lo_t - lo_o, 0.5 * (lo_t + hi_t - lo_o - hi_o), hi_t - hi_o])  # (3, 2)
    if mode == "box":
        rows.append(per_axis[1])
    elif mode == "edges":
        rows += [per_axis[1]] + [
            per_axis[1].at[axis].set(per_axis[end, axis]) for axis in (0, 1) for end in (0, 2)
        ]
    elif mode == "outline":
        rows += [jnp.stack([per_axis[i, 0], per_axis[j, 1]]) for i in range(3) for j in range(3)]
    xy = jnp.stack(rows)
    return jnp.concatenate([xy, jnp.zeros((xy.shape[0], 1), xy.dtype)], axis=-1)


class SearchCandidates(NamedTuple):
    """`search_candidates`' output, one row per candidate j = (angle j // P, placement j % P)."""

    angles: jax.Array  # (C,) rad: the goal turned back by this about its centroid
    cands: jax.Array  # (C, N, 3): the candidate goals, placed on the observation
    flows: jax.Array  # (C, N, 3): each candidate's flow from the observation
    fits: object  # RansacResult with (C, ...) leaves: each fit, in the goal's frame
    score: jax.Array  # (C,): by cfg.search_score, higher is better


def _candidate_goals(obs, goal, cfg: PolicyConfig, obs_mask=None, goal_mask=None):
    """(angles (C,), shifts (C, 3), cands (C, N, 3), cg (2,)): the goal turned back by each of
    cfg.search_angles angles about its centroid cg and put on the observation by each of
    `_placements(cfg.search_place)`; candidate j = (angle j // P, placement j % P)."""
    n_a = cfg.search_angles
    angles = jnp.arange(n_a, dtype=jnp.float32) * (2 * jnp.pi / n_a)
    cg = masked_stats(goal[:, :2], goal_mask)[0]
    turned = jax.vmap(lambda a: rotate_xy(goal, -a, cg))(angles)  # (A, N, 3), about the centroid
    shifts = jax.vmap(lambda t: _placements(t, obs, cfg.search_place, goal_mask, obs_mask))(
        turned
    )  # (A, P, 3)
    n_p = shifts.shape[1]
    angles = jnp.repeat(angles, n_p)
    shifts = shifts.reshape(-1, 3)
    cands = jnp.repeat(turned, n_p, axis=0) - shifts[:, None]  # (C, N, 3)
    return angles, shifts, cands, cg


def _candidate_fit(obs, flow, angle, shift, cg, key, cfg: PolicyConfig, obs_mask=None):
    """One candidate's RANSAC fit (goal ~ R obs + t, in the goal's own frame): its
    correspondence for obs_i, obs_i + f_i + shift turned forward by `angle` about the goal's
    centroid cg, fitted with cfg.search_hypotheses hypotheses."""
    target = rotate_xy(obs + flow + shift, angle, cg)
    coarse = dataclasses.replace(cfg.ransac, hypotheses=cfg.search_hypotheses)
    return ransac_align(obs, target - obs, key, coarse, mask=obs_mask)


# The search scores that read only a candidate's predicted shape, not its RANSAC fit: with
# them (and `search_top` 1) the search fits RANSAC to the chosen candidate alone.
_SHAPE_SCORES = ("shape", "shape-chamfer")


def _shape_score(obs, flow, cand, cfg: PolicyConfig, obs_mask=None, goal_mask=None):
    """A candidate's `search_score` "shape" or "shape-chamfer" (higher is better): how well the
    predicted shape obs + flow matches the candidate it was predicted for (kernel correlation,
    or minus the Chamfer distance)."""
    if cfg.search_score == "shape":
        return kernel_correlation(obs + flow, cand, cfg.shape_sigma)
    return -chamfer_distance(obs + flow, cand, obs_mask, goal_mask)


def _over_candidates(fn, xs, cfg: PolicyConfig):
    """fn mapped over the candidates' leading axis: all at once (`jax.vmap`, `search_batch` 0)
    or `search_batch` at a time (`jax.lax.map`; 1: one at a time). A vmap holds every
    candidate's attention at once, which on a CPU is slower than taking them in turn."""
    if cfg.search_batch == 0:
        return jax.vmap(fn)(xs)
    return jax.lax.map(fn, xs, batch_size=None if cfg.search_batch == 1 else cfg.search_batch)


def _check_masked_score(cfg: PolicyConfig, obs_mask, goal_mask) -> None:
    if (obs_mask is not None or goal_mask is not None) and cfg.search_score not in (
        "inliers",
        "shape-chamfer",
    ):
        raise InputError(
            f"search_score {cfg.search_score!r} has no masked form; padded clouds take "
            "'inliers' or 'shape-chamfer'"
        )


def search_candidates(
    flow_fn: Callable[[jax.Array, jax.Array], jax.Array],
    obs: jax.Array,
    goal: jax.Array,
    key: jax.Array,
    cfg: PolicyConfig,
    check_flow_fn: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
    obs_mask: jax.Array | None = None,
    goal_mask: jax.Array | None = None,
) -> SearchCandidates:
    """`rotation_search`'s candidates before the choice: the goal turned back by each of
    cfg.search_angles angles about its centroid and put on the observation by each of
    `_placements(cfg.search_place)`, each one's flow, its RANSAC fit (goal ~ R obs + t, in the
    goal's own frame) and its `cfg.search_score`. `check_flow_fn` (default `flow_fn`) is the
    FlowNet of `search_score="chamfer"`'s check. `obs_mask` and `goal_mask`, optional: the
    real points of padded clouds (camera input; the flow functions handle their own masks).
    The candidates' flows and scores are computed `cfg.search_batch` at a time
    (`_over_candidates`)."""
    _check_masked_score(cfg, obs_mask, goal_mask)
    angles, shifts, cands, cg = _candidate_goals(obs, goal, cfg, obs_mask, goal_mask)
    n_c = cands.shape[0]
    flows = _over_candidates(lambda c: iterative_flow(flow_fn, obs, c, cfg.iterations), cands, cfg)
    keys = jax.random.split(jax.random.fold_in(key, 1), n_c)
    fits = jax.vmap(lambda f, a, s, k: _candidate_fit(obs, f, a, s, cg, k, cfg, obs_mask))(
        flows, angles, shifts, keys
    )
    if cfg.search_score in _SHAPE_SCORES:
        # "shape": a FlowNet given a near-aligned goal predicts the goal's shape;
        # "shape-chamfer": with a FlowNet that ignores a residual turn, RANSAC's inliers count
        # the part it predicts still, right angle or not; the shape it predicts matches the
        # candidate best near the right one. No extra FlowNet pass.
        score = _over_candidates(
            lambda fc: _shape_score(obs, fc[0], fc[1], cfg, obs_mask, goal_mask),
            (flows, cands),
            cfg,
        )
    elif cfg.search_score == "chamfer":
        check = flow_fn if check_flow_fn is None else check_flow_fn
        score = -jax.vmap(lambda r: _fit_chamfer(check, obs, goal, r, cfg))(fits)
    else:
        score = fits.score
    return SearchCandidates(angles, cands, flows, fits, score)


def rotation_search(
    flow_fn: Callable[[jax.Array, jax.Array], jax.Array],
    obs: jax.Array,
    goal: jax.Array,
    key: jax.Array,
    cfg: PolicyConfig,
    check_flow_fn: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
    obs_mask: jax.Array | None = None,
    goal_mask: jax.Array | None = None,
):
    """The goal's in-plane pose relative to the observation, by search: a FlowNet trained on
    (nearly) aligned pairs gives good correspondences only near alignment, so try the goal
    turned back by each of cfg.search_angles angles and placed on the observation
    (`search_candidates`), fit RANSAC to each candidate's correspondences in the goal's own
    frame, and keep the best fit by `cfg.search_score` (default: the most inliers); then
    `search_refine` times align the goal by the fit so far, estimate the flow again and refit.
    `check_flow_fn` (default `flow_fn`) is the FlowNet of `search_score="chamfer"`'s check;
    the masks as for `search_candidates`. Returns a RansacResult (goal ~ R obs + t).

    With `search_batch` >= 1, a shape score and `search_top` 1 no candidate's fit but the chosen
    one's is read, so only that one is fitted, with the key it would have had among all: the
    same result as `search_candidates`' choice to float rounding, without the other
    candidates' RANSAC. `search_batch` 0 keeps the code path of the bundles' figures."""
    if cfg.search_score in _SHAPE_SCORES and cfg.search_top == 1 and cfg.search_batch:
        _check_masked_score(cfg, obs_mask, goal_mask)
        angles, shifts, cands, cg = _candidate_goals(obs, goal, cfg, obs_mask, goal_mask)

        def one(c):
            f = iterative_flow(flow_fn, obs, c, cfg.iterations)
            return f, _shape_score(obs, f, c, cfg, obs_mask, goal_mask)

        flows, score = _over_candidates(one, cands, cfg)
        best = jnp.argmax(score)
        keys = jax.random.split(jax.random.fold_in(key, 1), cands.shape[0])
        res = _candidate_fit(
            obs, flows[best], angles[best], shifts[best], cg, keys[best], cfg, obs_mask
        )
        return refine_alignment(flow_fn, obs, goal, res, key, cfg, obs_mask)
    found = search_candidates(flow_fn, obs, goal, key, cfg, check_flow_fn, obs_mask, goal_mask)
    fits, score = found.fits, found.score
    coarse = dataclasses.replace(cfg.ransac, hypotheses=cfg.search_hypotheses)
    if cfg.search_top > 1:
        # The best few candidates each re-estimated once from the goal aligned by their own fit
        # (which moves it by the fit's translation too, not only onto the centroid), then ranked
        # again: a fold shifts the cloth's centroid, so the right angle's first fit can be poor.
        top = jnp.argsort(-score)[: cfg.search_top]

        def again(i, k):
            r0 = jax.tree.map(lambda x: x[i], fits)
            aligned = (goal - r0.translation) @ r0.rotation
            f = iterative_flow(flow_fn, obs, aligned, cfg.iterations)
            target = (obs + f) @ r0.rotation.T + r0.translation
            return ransac_align(obs, target - obs, k, coarse, mask=obs_mask)

        fits = jax.vmap(again)(top, jax.random.split(jax.random.fold_in(key, 9), cfg.search_top))
        score = fits.score
    best = jnp.argmax(score)
    res = jax.tree.map(lambda x: x[best], fits)
    return refine_alignment(flow_fn, obs, goal, res, key, cfg, obs_mask)


def refine_alignment(flow_fn, obs, goal, res, key, cfg: PolicyConfig, obs_mask=None):
    """`res` (goal ~ R obs + t) re-estimated `cfg.search_refine` times: the goal aligned by the
    fit so far, its flow, and RANSAC (`cfg.ransac`, on the real points of `obs_mask`) on the
    correspondences carried back to the goal's frame. Returns a RansacResult."""
    for r in range(cfg.search_refine):
        aligned = (goal - res.translation) @ res.rotation  # row-wise R^T (g - t)
        f = iterative_flow(flow_fn, obs, aligned, cfg.iterations)
        target = (obs + f) @ res.rotation.T + res.translation
        res = ransac_align(
            obs, target - obs, jax.random.fold_in(key, 2 + r), cfg.ransac, mask=obs_mask
        )
    return res


def _fit_chamfer(flow_fn, obs, goal, res, cfg: PolicyConfig) -> jax.Array:
    """The Chamfer distance (m) of the predicted shape obs + flow to the goal aligned by `res`
    (goal ~ R obs + t), the flow being flow_fn's to that aligned goal."""
    aligned = (goal - res.translation) @ res.rotation  # row-wise R^T (g - t)
    return chamfer_distance(obs + iterative_flow(flow_fn, obs, aligned, cfg.iterations), aligned)


def shape_refine(flow_fn, obs: jax.Array, goal: jax.Array, res, cfg: PolicyConfig):
    """`res` (goal ~ R obs' + t for the cloth's goal shape obs') refined `cfg.shape_rounds`
    times: align the goal by the fit so far, estimate the flow to it, register the predicted
    shape obs + flow to the aligned goal (`shape_align_in_plane`: aligned ~ Rr (obs + flow) +
    tr, no index correspondence) and compose: R <- R Rr, t <- R tr + t. With
    `cfg.shape_guard` the fit returned is the one, of the first and each round's, whose
    predicted shape lies closest to its aligned goal (Chamfer). Returns `res` with the new
    rotation and translation."""
    rot, t = res.rotation, res.translation
    best = None  # shape_guard: (Chamfer distance, rotation, translation) of the best fit so far
    for _ in range(cfg.shape_rounds):
        aligned = (goal - t) @ rot  # row-wise R^T (g - t)
        flow = iterative_flow(flow_fn, obs, aligned, cfg.iterations)
        if cfg.shape_guard:
            best = _better(best, chamfer_distance(obs + flow, aligned), rot, t)
        weights = None
        if cfg.shape_static > 0.0:
            still = (jnp.linalg.norm(flow[:, :2], axis=-1) < cfg.shape_static).astype(obs.dtype)
            weights = jnp.where(jnp.sum(still) >= 0.1 * obs.shape[0], still, jnp.ones_like(still))
        r_r, t_r = shape_align_in_plane(
            obs + flow,
            aligned,
            max_deg=cfg.shape_max_deg,
            sigma=cfg.shape_sigma,
            weights=weights,
            grid=cfg.shape_grid,
        )
        rot, t = rot @ r_r, rot @ t_r + t
    if best is not None:
        aligned = (goal - t) @ rot
        flow = iterative_flow(flow_fn, obs, aligned, cfg.iterations)
        _, rot, t = _better(best, chamfer_distance(obs + flow, aligned), rot, t)
    return res._replace(rotation=rot, translation=t)


def _better(best, chamfer, rot, t):
    """The lower-Chamfer of `best` ((chamfer, rot, t) or None) and (chamfer, rot, t); a tie
    keeps `best`."""
    if best is None:
        return chamfer, rot, t
    take = chamfer < best[0]
    return tuple(jnp.where(take, a, b) for a, b in zip((chamfer, rot, t), best, strict=True))


def estimate_alignment(
    flow_fn,
    obs: jax.Array,
    goal: jax.Array,
    key: jax.Array,
    cfg: PolicyConfig,
    first_flow_fn=None,
):
    """Steps 1-2 with estimated correspondence: the first pass (`cfg.first_pass`: RANSAC on the
    iterative flow to the goal as given, or `rotation_search`), then `shape_refine` when
    cfg.shape_rounds > 0. `first_flow_fn` (default `flow_fn`) is the first pass's FlowNet: a
    bundle's alignment FlowNet, trained on near-aligned goals, when it has one; the shape
    rounds use `flow_fn`, whose predicted shape is sharpest at alignment, averaged over
    `cfg.flow_average`'s maps as the second pass is (the search's per-candidate checks are
    not: one pass each). Returns a RansacResult (goal ~ R obs' + t)."""
    first = flow_fn if first_flow_fn is None else first_flow_fn
    if cfg.first_pass == "search":
        res = rotation_search(first, obs, goal, key, cfg, check_flow_fn=flow_fn)
    else:
        res = ransac_align(obs, iterative_flow(first, obs, goal, cfg.iterations), key, cfg.ransac)
    if cfg.shape_rounds > 0:
        maps = FLOW_AVERAGES[cfg.flow_average]

        def shape_flow_fn(o, g):
            return flow_averaged(flow_fn, o, g, maps)

        res = shape_refine(shape_flow_fn, obs, goal, res, cfg)
    return res


def alignment_shift(goal, goal_aligned):
    """How far an alignment moves the goal: the root mean square over the vertices of
    |goal_aligned - goal| (m), the quantity `PolicyConfig.identity_tolerance` bounds."""
    return jnp.sqrt(jnp.mean(jnp.sum((goal_aligned - goal) ** 2, axis=-1)))


def identity_check(
    flow_fn,
    obs,
    goal,
    goal_aligned,
    flow,
    iterations: int,
    obs_mask=None,
    goal_mask=None,
    tolerance=0.0,
):
    """`PolicyConfig.keep_identity`'s test: is the goal as given explained at least as well as
    the goal aligned by the fit? `flow` is the flow to `goal_aligned`. Returns (keep, the flow
    to the goal as given): keep () bool when the Chamfer distance of the predicted shape
    obs + flow to its goal is no larger for the goal as given. The masks, optional, name the
    real points of padded clouds; `tolerance` is `chamfer_distance`'s."""
    flow_id = iterative_flow(flow_fn, obs, goal, iterations)
    keep = chamfer_distance(
        obs + flow_id, goal, obs_mask, goal_mask, tolerance
    ) <= chamfer_distance(obs + flow, goal_aligned, obs_mask, goal_mask, tolerance)
    return keep, flow_id
