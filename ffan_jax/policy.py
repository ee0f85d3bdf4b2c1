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
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jraph
import numpy as np
from flax import nnx

from ffan_jax.align.ransac import RansacConfig, ransac_align
from ffan_jax.align.shape import chamfer_distance, kernel_correlation, shape_align_in_plane
from ffan_jax.models.picknet import picknet1_features, picknet2_features

__all__ = [
    "Action",
    "PolicyConfig",
    "check_scene",
    "estimate_alignment",
    "flow_averaged",
    "FLOW_AVERAGES",
    "alignment_shift",
    "identity_check",
    "iterative_flow",
    "make_action",
    "make_policy",
    "SearchCandidates",
    "rotation_search",
    "search_candidates",
    "map_best_picks",
    "second_pass_maps",
    "shape_refine",
]

CORRESPONDENCES = ("estimated", "gt")
FLOWS = ("predicted", "gt")
FIRST_PASSES = ("flow", "search")
SEARCH_PLACES = ("centroid", "box", "edges", "outline")
SEARCH_SCORES = ("inliers", "shape", "chamfer", "shape-chamfer")
PICK_COMBINES = ("mean", "best")
# `PolicyConfig.flow_average`: the in-plane linear maps (about the observation's centroid) whose
# flows the shape rounds and the second pass average. "mesh": the symmetries of the simulator's
# triangulated square grid that keep its diagonal edges diagonal in the same direction: the
# identity, the half turn and the reflections across the lines x = y and x = -y (a quarter turn
# or a reflection across an axis flips the diagonals, which the edge features see, and gives a
# scene no FlowNet was trained on). "half-turn": the first two.
FLOW_AVERAGES = {
    "none": (((1.0, 0.0), (0.0, 1.0)),),
    "half-turn": (((1.0, 0.0), (0.0, 1.0)), ((-1.0, 0.0), (0.0, -1.0))),
    "mesh": (
        ((1.0, 0.0), (0.0, 1.0)),
        ((-1.0, 0.0), (0.0, -1.0)),
        ((0.0, 1.0), (1.0, 0.0)),
        ((0.0, -1.0), (-1.0, 0.0)),
    ),
}


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    iterations: int = 3  # K of Alg. 1
    align: bool = True  # False: the paper's aligned setting (no RANSAC)
    correspondence: str = "estimated"  # "gt": RANSAC on the index-matched goal - obs
    # "gt": an oracle FlowNet, the index-matched goal - obs, for the picks' input and the
    # places, and no alignment (the flow already carries the goal's pose). It bounds what a
    # better FlowNet can give (`ffan eval --method ffan-gtflow`).
    flow: str = "predicted"
    ransac: RansacConfig = RansacConfig(in_plane=True)
    gaussian_sigma: float = 0.02  # m, PickNet2's channel at p1 (match the PickNet config)
    min_action: float = 0.027  # m; FFN drops an arm whose action is under 10 px (2.7 mm/px)
    min_pick_separation: float = 0.08  # m; FFN keeps only arm 1 when picks are under 30 px
    # How the estimated alignment gets its correspondences: "flow" (the paper: one iterative
    # flow to the goal as given) or "search" (`rotation_search`: the goal turned by each of
    # `search_angles` candidate angles, a flow and a RANSAC fit for each, the most inliers
    # kept, then `search_refine` re-estimates from the goal aligned so far).
    first_pass: str = "flow"
    search_angles: int = 24
    search_refine: int = 2
    search_hypotheses: int = 1024  # RANSAC M per candidate (the refinements use `ransac`'s)
    # Where each turned candidate goal is put before its flow (`_placements`): "centroid" (its
    # centroid on the observation's), "box" (also its bounding box's centre on the
    # observation's), "edges" (also the box's low or high edge, in x or in y) or "outline"
    # (the centroid and all 9 placements that line the boxes up per axis by the low edges, the
    # centres or the high edges). A fold moves the centroid (a half fold by a quarter of the
    # cloth) but keeps part of the outline.
    search_place: str = "centroid"
    # How the search ranks its candidates: "inliers" (RANSAC's count), "shape" (the kernel
    # correlation of the predicted shape obs + flow with the candidate goal) or "chamfer" (each
    # candidate's RANSAC fit checked: the goal aligned by the fit, the main FlowNet's flow to
    # it, and the Chamfer distance of the predicted shape obs + flow to that aligned goal, the
    # lowest kept; a FlowNet reproduces a goal's shape when the goal is a fold away, and not
    # when it is turned wrong. It costs one more FlowNet pass per candidate).
    search_score: str = "inliers"
    # > 1: the search's best `search_top` candidates are re-estimated once each from the goal
    # aligned by their own fit, and ranked again by inliers.
    search_top: int = 1
    # After either first pass (estimated correspondence only), `shape_rounds` times: the flow
    # to the goal aligned so far, then `shape_align_in_plane` of the predicted shape obs + flow
    # to that aligned goal (a residual of at most `shape_max_deg`, kernel width `shape_sigma`
    # m), composed into the alignment. 0 = the paper's RANSAC alone.
    shape_rounds: int = 0
    shape_max_deg: float = 8.0
    shape_sigma: float = 0.01
    # > 0: the shape rounds weigh only the vertices whose predicted flow is under this (m, in
    # the plane), the part of the cloth the fold leaves in place, whose predicted shape is
    # exact; the whole cloth when fewer than a tenth of the vertices are that still. 0: all.
    shape_static: float = 0.0
    # True: each shape round's result is kept only when it explains the goal better: the
    # Chamfer distance of the predicted shape obs + flow to the goal aligned by the fit (the
    # main FlowNet's flow to it, as `search_score="chamfer"` and `keep_identity` measure it)
    # is lower than the best fit's so far, which is returned. A round can pull a fold whose
    # predicted shape is poor further off; the guard undoes that. One more FlowNet pass.
    shape_guard: bool = False
    # True: after the estimated alignment, keep the goal as given instead when that explains
    # it at least as well: the Chamfer distance of the predicted shape obs + flow to the goal
    # as given is at most that to the goal aligned by the fit (`chamfer_distance`, the main
    # FlowNet's flow to each). An aligned goal needs no alignment, and on a goal that a half
    # turn leaves nearly the same shape the search may return the turn. Two FlowNet passes.
    keep_identity: bool = False
    # > 0: an estimated alignment (either correspondence) that moves the goal by at most this
    # (m, the root mean square over the vertices of |goal aligned - goal|) is replaced by no
    # alignment before the second pass. A simulated fold drags the part it leaves in place by
    # a millimetre or two (`experiments/tools/alignment_floor.py`), and a fit to that drag
    # only re-aims the places at a slip that executing the fold produces again. 0: off.
    identity_tolerance: float = 0.0
    # > 1: the second pass (the flow to the aligned goal and both PickNets' logits) is the
    # mean over the scene turned in-plane by `turns` evenly spaced angles about the
    # observation's centroid, each flow turned back (`second_pass_maps`). Turning the whole scene
    # changes nothing physical, so the mean is what the networks, which read absolute
    # positions, would give were they equivariant to those turns; with 2, a goal aligned a
    # half turn off (as good a goal for a flat cloth) gets the same action. `turns` times the
    # second pass's networks. 1 = the paper's single pass.
    turns: int = 1
    # The main FlowNet's flow at (near) alignment, in the shape rounds and the second pass (so
    # the places and PickNet's input; not PickNet's logits, nor the search's per-candidate
    # checks), averaged over the scene mapped by each of `FLOW_AVERAGES[flow_average]`, each
    # flow mapped back: the mean is what the FlowNet, which reads absolute positions, would give
    # were it equivariant to the cloth mesh's symmetries. len(maps) times those passes.
    # "none" = the paper's single pass.
    flow_average: str = "none"
    # Both PickNets' logits averaged over the scene mapped by each of
    # `FLOW_AVERAGES[pick_average]` (composed with `turns`' turns), the logits kept per vertex:
    # the mean is what PickNet would give were it equivariant to the cloth mesh's symmetries,
    # so that two poses of one fold that the symmetries map onto each other (a goal aligned a
    # half turn off, say, which the aligned metric counts as right) get the mapped picks.
    # len(maps) times the PickNet passes. "none" = the paper's single pass.
    pick_average: str = "none"
    # How the PickNets' outputs over `pick_average`'s maps become one pair of picks: "mean"
    # (the logits averaged, above) or "best" (`map_best_picks`: each mapped scene's own picks,
    # pick 1 by PickNet1's argmax and pick 2 by PickNet2's given it, and the pair of the map
    # whose two picks PickNet scores most likely, the sum of their log-sigmoid logits). "best"
    # keeps one map's whole decision, where the mean can blend two maps' different grasps.
    pick_combine: str = "mean"

    def __post_init__(self):
        if self.iterations < 1:
            raise ValueError(f"iterations (K) must be >= 1, got {self.iterations}")
        if self.turns < 1:
            raise ValueError(f"turns must be >= 1, got {self.turns}")
        if self.search_score not in SEARCH_SCORES:
            raise ValueError(
                f"unknown search_score {self.search_score!r}; choose from {SEARCH_SCORES}"
            )
        if self.search_place not in SEARCH_PLACES:
            raise ValueError(
                f"unknown search_place {self.search_place!r}; choose from {SEARCH_PLACES}"
            )
        if self.first_pass not in FIRST_PASSES:
            raise ValueError(f"unknown first_pass {self.first_pass!r}; choose from {FIRST_PASSES}")
        if not 1 <= self.search_top <= self.search_angles:
            raise ValueError(f"search_top must be in [1, search_angles], got {self.search_top}")
        if self.search_angles < 1 or self.search_refine < 0 or self.search_hypotheses < 1:
            raise ValueError(
                "search_angles and search_hypotheses must be >= 1 and search_refine >= 0, got "
                f"{self.search_angles}, {self.search_hypotheses}, {self.search_refine}"
            )
        if not self.identity_tolerance >= 0.0:
            raise ValueError(f"identity_tolerance must be >= 0, got {self.identity_tolerance}")
        if not self.shape_static >= 0.0:
            raise ValueError(f"shape_static must be >= 0, got {self.shape_static}")
        if self.shape_rounds < 0 or self.shape_max_deg <= 0 or self.shape_sigma <= 0:
            raise ValueError(
                "shape_rounds must be >= 0 and shape_max_deg, shape_sigma > 0, got "
                f"{self.shape_rounds}, {self.shape_max_deg}, {self.shape_sigma}"
            )
        if self.flow_average not in FLOW_AVERAGES:
            raise ValueError(
                f"unknown flow_average {self.flow_average!r}; choose from {tuple(FLOW_AVERAGES)}"
            )
        if self.pick_average not in FLOW_AVERAGES:
            raise ValueError(
                f"unknown pick_average {self.pick_average!r}; choose from {tuple(FLOW_AVERAGES)}"
            )
        if self.pick_combine not in PICK_COMBINES:
            raise ValueError(
                f"unknown pick_combine {self.pick_combine!r}; choose from {PICK_COMBINES}"
            )
        if self.flow not in FLOWS:
            raise ValueError(f"unknown flow {self.flow!r}; choose from {FLOWS}")
        if self.correspondence not in CORRESPONDENCES:
            raise ValueError(
                f"unknown correspondence {self.correspondence!r}; choose from {CORRESPONDENCES}"
            )


class Action(NamedTuple):
    pick: jax.Array  # (2, 3) pick points, NaN rows for an inactive arm
    place: jax.Array  # (2, 3) place points = pick + flow, NaN rows for an inactive arm
    pick_vertex: jax.Array  # (2,) int32 node ids, -1 for an inactive arm
    arms: jax.Array  # (2,) bool
    flow: jax.Array  # (N, 3) the flow to the aligned goal (step 4)
    rotation: jax.Array  # (3, 3) goal ~ rotation @ obs + translation (identity if not aligned)
    translation: jax.Array  # (3,)
    inliers: jax.Array  # () int32 RANSAC inlier count (N if not aligned)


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
        raise ValueError(f"iterations must be >= 1, got {iterations}")

    def body(_, carry):
        c_hat, f_bar = carry
        f = flow_fn(c_hat, goal)
        return c_hat + f, f_bar + f

    _, f_bar = jax.lax.fori_loop(0, iterations, body, (obs, jnp.zeros_like(obs)))
    return f_bar


def _turn(x, angle, centre):
    """x (N, 3) turned in-plane by `angle` about `centre` (2,)."""
    c, sn = jnp.cos(angle), jnp.sin(angle)
    rot = jnp.array([[c, -sn], [sn, c]])
    return jnp.concatenate([(x[:, :2] - centre) @ rot.T + centre, x[:, 2:]], axis=-1)


def map_averaged(fn: Callable, obs: jax.Array, maps) -> Callable:
    """fn(o, vectors, points) -> per-vertex output averaged over the scene mapped in-plane by
    each orthogonal 2 x 2 matrix M of `maps` (x -> M (x - c) + c, c obs's xy centroid).

    The returned g(vectors, points) calls fn(mapped obs, mapped `vectors` (N, 3) flow-like
    arrays (x -> M x), mapped `points` (..., 3) positions) for each map; fn's output is (N,)
    logits (kept) or (N, 3) flows (mapped back by M^T), and their mean is returned. vectors and
    points may be None (not passed on). A single identity map is fn itself."""
    maps = [np.asarray(m, np.float32) for m in maps]
    if len(maps) == 1 and np.array_equal(maps[0], np.eye(2)):
        return lambda vectors=None, points=None: fn(obs, vectors, points)
    centre = jnp.mean(obs[:, :2], axis=0)
    zero = jnp.zeros(2)

    def g(vectors=None, points=None):
        outs = []
        for m in maps:
            v = None if vectors is None else _mapped(vectors, m, zero)
            p = None if points is None else _mapped(points.reshape(-1, 3), m, centre)
            p = None if points is None else p.reshape(points.shape)
            out = fn(_mapped(obs, m, centre), v, p)
            outs.append(out if out.ndim == 1 else _mapped(out, m.T, zero))
        return sum(outs) / len(maps)

    return g


def map_best_picks(logits1: Callable, logits2: Callable, obs, flow, maps):
    """`PolicyConfig.pick_combine` "best": the picks (v1, v2) of the scene mapped in-plane by
    the one orthogonal 2 x 2 matrix M of `maps` (x -> M (x - c) + c, c obs's xy centroid; flow
    -> M flow) on which PickNet is surest of its pair.

    logits1(o, f, None) and logits2(o, f, p1) -> (N,) logits, as `map_averaged`'s fn. On each
    mapped scene v1 = argmax logits1 and v2 = argmax logits2 given the mapped pick obs[v1]; the
    map kept is the one with the largest log sigmoid(logits1[v1]) + log sigmoid(logits2[v2]),
    PickNet's (trained as per-vertex probabilities) log-likelihood of its two picks. The maps
    move positions only, so a vertex id means the same vertex under every map. A single
    identity map gives the plain argmax picks."""
    maps = [np.asarray(m, np.float32) for m in maps]
    centre = jnp.mean(obs[:, :2], axis=0)
    zero = jnp.zeros(2)
    v1s, v2s, scores = [], [], []
    for m in maps:
        o, f = _mapped(obs, m, centre), _mapped(flow, m, zero)
        l1 = logits1(o, f, None)
        v1 = jnp.argmax(l1)
        l2 = logits2(o, f, o[v1])
        v2 = jnp.argmax(l2)
        v1s.append(v1)
        v2s.append(v2)
        scores.append(jax.nn.log_sigmoid(l1[v1]) + jax.nn.log_sigmoid(l2[v2]))
    best = jnp.argmax(jnp.stack(scores))
    return jnp.stack(v1s)[best], jnp.stack(v2s)[best]


def flow_averaged(flow_fn: Callable, obs: jax.Array, goal: jax.Array, maps) -> jax.Array:
    """`PolicyConfig.flow_average`: the mean over the orthogonal 2 x 2 matrices M of `maps` of
    M^T flow_fn(M obs, M goal), both clouds mapped in-plane about obs's xy centroid (per cloud
    for a batch). flow_fn(obs, goal) -> flow, all (..., N, 3). A single identity map is
    flow_fn itself, untouched by float rounding."""
    maps = [np.asarray(m, np.float32) for m in maps]
    if len(maps) == 1 and np.array_equal(maps[0], np.eye(2)):
        return flow_fn(obs, goal)
    centre = jnp.mean(obs[..., :2], axis=-2, keepdims=True)
    zero = jnp.zeros(2)
    out = [
        _mapped(flow_fn(_mapped(obs, m, centre), _mapped(goal, m, centre)), m.T, zero) for m in maps
    ]
    return sum(out) / len(maps)


def second_pass_maps(cfg: PolicyConfig, average: str | None = None) -> list[np.ndarray]:
    """The maps the second pass's flow is averaged over: each of `cfg.turns` evenly spaced turns
    composed with each of `FLOW_AVERAGES[average]` (default `cfg.flow_average`; the picks'
    maps pass `cfg.pick_average`)."""
    turns = [2.0 * np.pi * k / cfg.turns for k in range(cfg.turns)]
    return [
        np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ np.asarray(m)
        for a in turns
        for m in FLOW_AVERAGES[cfg.flow_average if average is None else average]
    ]


def _mapped(x, m, centre):
    """x (..., N, 3) mapped in-plane by the 2 x 2 matrix m about `centre` (..., 2)."""
    return jnp.concatenate([(x[..., :2] - centre) @ m.T + centre, x[..., 2:]], axis=-1)


def _placements(turned: jax.Array, obs: jax.Array, mode: str) -> jax.Array:
    """(P, 3) shifts s: the candidate goal is `turned - s`. "centroid": P = 1, the centroid on
    the observation's; "box": P = 2, that and the bounding boxes' centres together; "edges":
    P = 6, those and the box's low or high edge on the observation's, in x or in y (the other
    axis centred); "outline": P = 10, the centroid and the 9 bounding-box placements (per axis x
    and y: the low edges together, the centres, or the high edges)."""
    rows = [turned[:, :2].mean(0) - obs[:, :2].mean(0)]
    lo_t, hi_t = turned[:, :2].min(0), turned[:, :2].max(0)
    lo_o, hi_o = obs[:, :2].min(0), obs[:, :2].max(0)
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


def search_candidates(
    flow_fn: Callable[[jax.Array, jax.Array], jax.Array],
    obs: jax.Array,
    goal: jax.Array,
    key: jax.Array,
    cfg: PolicyConfig,
    check_flow_fn: Callable[[jax.Array, jax.Array], jax.Array] | None = None,
) -> SearchCandidates:
    """`rotation_search`'s candidates before the choice: the goal turned back by each of
    cfg.search_angles angles about its centroid and put on the observation by each of
    `_placements(cfg.search_place)`, each one's flow, its RANSAC fit (goal ~ R obs + t, in the
    goal's own frame) and its `cfg.search_score`. `check_flow_fn` (default `flow_fn`) is the
    FlowNet of `search_score="chamfer"`'s check."""
    n_a = cfg.search_angles
    angles = jnp.arange(n_a, dtype=jnp.float32) * (2 * jnp.pi / n_a)
    cg = goal[:, :2].mean(0)
    turned = jax.vmap(lambda a: _turn(goal, -a, cg))(angles)  # (A, N, 3), about the centroid
    shifts = jax.vmap(lambda t: _placements(t, obs, cfg.search_place))(turned)  # (A, P, 3)
    n_p = shifts.shape[1]
    angles = jnp.repeat(angles, n_p)  # candidate j = (angle j // P, placement j % P)
    shifts = shifts.reshape(-1, 3)
    cands = jnp.repeat(turned, n_p, axis=0) - shifts[:, None]  # (C, N, 3)
    n_c = cands.shape[0]
    flows = jax.vmap(lambda c: iterative_flow(flow_fn, obs, c, cfg.iterations))(cands)
    # Candidate j's correspondence for obs_i, in the goal's frame: turn (obs_i + f_i + shift_j)
    # forward by angle j about the goal's centroid.
    targets = jax.vmap(lambda f, a, s: _turn(obs + f + s, a, cg))(flows, angles, shifts)
    coarse = dataclasses.replace(cfg.ransac, hypotheses=cfg.search_hypotheses)
    keys = jax.random.split(jax.random.fold_in(key, 1), n_c)
    fits = jax.vmap(lambda t, k: ransac_align(obs, t - obs, k, coarse))(targets, keys)
    if cfg.search_score == "shape":
        # How well the predicted shape obs + f matches the candidate it was predicted for: a
        # FlowNet given a near-aligned goal predicts the goal's shape.
        score = jax.vmap(lambda f, c: kernel_correlation(obs + f, c, cfg.shape_sigma))(flows, cands)
    elif cfg.search_score == "shape-chamfer":
        # The Chamfer distance of the predicted shape obs + f to the candidate it was predicted
        # for, the lowest kept: with a FlowNet that ignores a residual turn, RANSAC's inliers
        # count the part it predicts still, right angle or not; the shape it predicts matches
        # the candidate best near the right one. No extra FlowNet pass.
        score = -jax.vmap(lambda f, c: chamfer_distance(obs + f, c))(flows, cands)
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
):
    """The goal's in-plane pose relative to the observation, by search: a FlowNet trained on
    (nearly) aligned pairs gives good correspondences only near alignment, so try the goal
    turned back by each of cfg.search_angles angles and placed on the observation
    (`search_candidates`), fit RANSAC to each candidate's correspondences in the goal's own
    frame, and keep the best fit by `cfg.search_score` (default: the most inliers); then
    `search_refine` times align the goal by the fit so far, estimate the flow again and refit.
    `check_flow_fn` (default `flow_fn`) is the FlowNet of `search_score="chamfer"`'s check.
    Returns a RansacResult (goal ~ R obs + t)."""
    found = search_candidates(flow_fn, obs, goal, key, cfg, check_flow_fn)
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
            return ransac_align(obs, target - obs, k, coarse)

        fits = jax.vmap(again)(top, jax.random.split(jax.random.fold_in(key, 9), cfg.search_top))
        score = fits.score
    best = jnp.argmax(score)
    res = jax.tree.map(lambda x: x[best], fits)
    for r in range(cfg.search_refine):
        aligned = (goal - res.translation) @ res.rotation  # row-wise R^T (g - t)
        f = iterative_flow(flow_fn, obs, aligned, cfg.iterations)
        target = (obs + f) @ res.rotation.T + res.translation
        res = ransac_align(obs, target - obs, jax.random.fold_in(key, 2 + r), cfg.ransac)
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
            obs + flow, aligned, max_deg=cfg.shape_max_deg, sigma=cfg.shape_sigma, weights=weights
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


def identity_check(flow_fn, obs, goal, goal_aligned, flow, iterations: int):
    """`PolicyConfig.keep_identity`'s test: is the goal as given explained at least as well as
    the goal aligned by the fit? `flow` is the flow to `goal_aligned`. Returns (keep, the flow
    to the goal as given): keep () bool when the Chamfer distance of the predicted shape
    obs + flow to its goal is no larger for the goal as given."""
    flow_id = iterative_flow(flow_fn, obs, goal, iterations)
    keep = chamfer_distance(obs + flow_id, goal) <= chamfer_distance(obs + flow, goal_aligned)
    return keep, flow_id


def check_scene(obs, goal) -> None:
    """Raise ValueError/TypeError on clouds the policy cannot use.

    Shapes and dtypes are checked always (at trace time under jit); NaN/inf only when the
    arrays are concrete, since a traced value cannot be inspected.
    """
    o, g = jnp.shape(obs), jnp.shape(goal)
    if len(o) != 2 or o[-1] != 3 or o != g:
        raise ValueError(f"obs and goal must both be (N, 3), got {o} and {g}")
    if o[0] < 3:
        raise ValueError(f"clouds need at least 3 points, got N={o[0]}")
    for name, x in (("obs", obs), ("goal", goal)):
        if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
            raise TypeError(f"{name} must be floating point, got {jnp.result_type(x)}")
        if not isinstance(x, jax.core.Tracer):
            arr = np.asarray(x)
            if not np.isfinite(arr).all():
                raise ValueError(f"{name} contains NaN or inf")
            if np.abs(arr).max() > 1e4:
                raise ValueError(f"{name} has coordinates beyond +-10000 m")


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
        check_scene(obs, goal)
        if (agd is None) != ("align_flownet" not in params):
            raise ValueError("params and graphdefs must both have align_flownet, or neither")
        flownet = nnx.merge(fgd, params["flownet"])
        picknets = nnx.merge(pgd, params["picknet"])
        obs = obs.astype(jnp.float32)
        goal = goal.astype(jnp.float32)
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
