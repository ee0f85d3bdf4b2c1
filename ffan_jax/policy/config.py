"""The FFAN policy's settings: `PolicyConfig`, its choices, and the in-plane maps of the cloth
mesh over which the policy averages its networks (`FLOW_AVERAGES`)."""

from __future__ import annotations

import dataclasses

from ffan_jax.align.ransac import RansacConfig
from ffan_jax.errors import InputError

__all__ = ["FLOW_AVERAGES", "PICK_COMBINES", "SEARCH_PLACES", "SEARCH_SCORES", "PolicyConfig"]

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
    # How many candidates' flows the search computes at once: 0, all of them (one `vmap`); n >=
    # 1, n at a time (`jax.lax.map`; 1: one by one). The results are the same to float
    # rounding; on a CPU one by one is faster (docs/camera.md, "A faster search").
    search_batch: int = 0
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
    # m), composed into the alignment. 0 = the paper's RANSAC alone. The camera policy's rounds
    # register the predicted shape's top layer and compose only the turn
    # (`ffan_jax.policy.camera.shape_rounds`).
    shape_rounds: int = 0
    shape_max_deg: float = 8.0
    shape_sigma: float = 0.01
    # > 0: each round's kernel correlation is read from the goal's kernel field on that many
    # grid nodes a side (`ffan_jax.align.shape.kernel_field`, built once per round), instead of
    # summed over every pair of points for every angle tried (0: exact). 128 nodes keep the
    # correlation within 0.5% (about 0.1% on camera clouds) and cut a round's registration
    # about fortyfold at 1,000 points (docs/camera.md, "A faster search").
    shape_grid: int = 0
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
            raise InputError(f"iterations (K) must be >= 1, got {self.iterations}")
        if self.turns < 1:
            raise InputError(f"turns must be >= 1, got {self.turns}")
        if self.search_score not in SEARCH_SCORES:
            raise InputError(
                f"unknown search_score {self.search_score!r}; choose from {SEARCH_SCORES}"
            )
        if self.search_place not in SEARCH_PLACES:
            raise InputError(
                f"unknown search_place {self.search_place!r}; choose from {SEARCH_PLACES}"
            )
        if self.first_pass not in FIRST_PASSES:
            raise InputError(f"unknown first_pass {self.first_pass!r}; choose from {FIRST_PASSES}")
        if not 1 <= self.search_top <= self.search_angles:
            raise InputError(f"search_top must be in [1, search_angles], got {self.search_top}")
        if self.search_batch < 0:
            raise InputError(f"search_batch must be >= 0, got {self.search_batch}")
        if self.search_angles < 1 or self.search_refine < 0 or self.search_hypotheses < 1:
            raise InputError(
                "search_angles and search_hypotheses must be >= 1 and search_refine >= 0, got "
                f"{self.search_angles}, {self.search_hypotheses}, {self.search_refine}"
            )
        if not self.identity_tolerance >= 0.0:
            raise InputError(f"identity_tolerance must be >= 0, got {self.identity_tolerance}")
        if not self.shape_static >= 0.0:
            raise InputError(f"shape_static must be >= 0, got {self.shape_static}")
        if self.shape_rounds < 0 or self.shape_max_deg <= 0 or self.shape_sigma <= 0:
            raise InputError(
                "shape_rounds must be >= 0 and shape_max_deg, shape_sigma > 0, got "
                f"{self.shape_rounds}, {self.shape_max_deg}, {self.shape_sigma}"
            )
        if self.shape_grid != 0 and self.shape_grid < 8:
            raise InputError(f"shape_grid must be 0 (exact) or >= 8 nodes, got {self.shape_grid}")
        if self.flow_average not in FLOW_AVERAGES:
            raise InputError(
                f"unknown flow_average {self.flow_average!r}; choose from {tuple(FLOW_AVERAGES)}"
            )
        if self.pick_average not in FLOW_AVERAGES:
            raise InputError(
                f"unknown pick_average {self.pick_average!r}; choose from {tuple(FLOW_AVERAGES)}"
            )
        if self.pick_combine not in PICK_COMBINES:
            raise InputError(
                f"unknown pick_combine {self.pick_combine!r}; choose from {PICK_COMBINES}"
            )
        if self.flow not in FLOWS:
            raise InputError(f"unknown flow {self.flow!r}; choose from {FLOWS}")
        if self.correspondence not in CORRESPONDENCES:
            raise InputError(
                f"unknown correspondence {self.correspondence!r}; choose from {CORRESPONDENCES}"
            )
