"""Iterative flow and the FFAN policy: K=1 equals one FlowNet call, jit/vmap safety, alignment."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ffan_jax.align import RansacConfig
from ffan_jax.config import load_config
from ffan_jax.data.loader import single_graph
from ffan_jax.models import create_model
from ffan_jax.policy import PolicyConfig, iterative_flow, make_policy
from ffan_jax.sim import LEGACY_OVERRIDES, ClothConfig, ClothSim

GRID = 10


@pytest.fixture(scope="module")
def scene():
    # Made by the legacy simulator, whose fold turns this cloth by under 0.1 deg, the exact
    # pose the tests' turns and moves are measured against; today's turns it by 0.24 deg (the
    # mesh's diagonals are not symmetric), which a test of the policy's bookkeeping would have
    # to carry through every angle and fit.
    sim = ClothSim(ClothConfig(grid=GRID, **LEGACY_OVERRIDES))
    obs = sim.positions().astype(np.float32)
    v = [0, GRID - 1]
    sim.pick_and_place(obs[v], obs[v] + np.array([[0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]))
    goal = sim.positions().astype(np.float32)
    graph = single_graph(sim.edges, GRID * GRID)
    sim.close()
    return obs, goal, graph


@pytest.fixture(scope="module")
def nets():
    c = load_config("test")
    flownet = create_model("flownet", c["flownet"]["model"], seed=0)
    pm = c["picknet"]["model"]
    picknets = nnx.Dict(
        {
            "picknet1": create_model("picknet1", pm, seed=1),
            "picknet2": create_model("picknet2", pm, seed=2),
        }
    )
    fgd, fp = nnx.split(flownet)
    pgd, pp = nnx.split(picknets)
    return {"flownet": fgd, "picknet": pgd}, {"flownet": fp, "picknet": pp}, flownet


def _rot_z(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)


def test_iterative_flow_k1_is_one_call_and_k2_composes(scene, nets):
    obs, goal, graph = scene
    flownet = nets[2]

    def fn(o, g):
        return flownet(graph, o[None], g[None])[0]

    one = fn(jnp.asarray(obs), jnp.asarray(goal))
    np.testing.assert_allclose(
        np.asarray(iterative_flow(fn, obs, goal, 1)), np.asarray(one), atol=1e-6
    )
    two = one + fn(jnp.asarray(obs) + one, jnp.asarray(goal))
    got = jax.jit(lambda o, g: iterative_flow(fn, o, g, 2))(obs, goal)
    np.testing.assert_allclose(np.asarray(got), np.asarray(two), atol=1e-5)
    # Batched clouds (B, N, 3) work too: vmap over scenes.
    batched = jax.vmap(lambda o, g: iterative_flow(fn, o, g, 2))(
        jnp.stack([obs, obs]), jnp.stack([goal, goal])
    )
    np.testing.assert_allclose(np.asarray(batched[1]), np.asarray(two), atol=1e-5)
    with pytest.raises(ValueError, match="iterations"):
        iterative_flow(fn, obs, goal, 0)


def test_policy_jit_and_vmap_safe(scene, nets):
    obs, goal, graph = scene
    gds, params, _ = nets
    policy = make_policy(gds, PolicyConfig(ransac=RansacConfig(hypotheses=256, in_plane=True)))
    one = jax.jit(policy)
    goals = np.stack([goal, (goal - goal.mean(0)) @ _rot_z(90).T + goal.mean(0), goal])
    keys = jax.random.split(jax.random.key(0), 3)
    batch = jax.jit(jax.vmap(policy, in_axes=(None, 0, 0, None, 0)))(
        params, np.stack([obs] * 3), goals, graph, keys
    )
    for i in range(3):
        a = one(params, obs, goals[i], graph, keys[i])
        np.testing.assert_array_equal(np.asarray(a.pick_vertex), np.asarray(batch.pick_vertex[i]))
        np.testing.assert_allclose(np.asarray(a.flow), np.asarray(batch.flow[i]), atol=1e-5)
        np.testing.assert_allclose(np.asarray(a.rotation), np.asarray(batch.rotation[i]), atol=1e-5)
        arms = np.asarray(a.arms)
        assert np.all(np.isfinite(np.asarray(a.place)[arms]))
        assert np.all(np.isnan(np.asarray(a.place)[~arms]))
        np.testing.assert_array_equal(np.asarray(a.pick_vertex) >= 0, arms)
        # place = pick + flow at the pick node, in the observation's frame.
        v = np.asarray(a.pick_vertex)[arms]
        np.testing.assert_allclose(
            np.asarray(a.place)[arms], obs[v] + np.asarray(a.flow)[v], atol=1e-6
        )


def test_gt_correspondence_recovers_goal_rotation(scene, nets):
    obs, goal, graph = scene
    gds, params, _ = nets
    cfg = PolicyConfig(correspondence="gt", ransac=RansacConfig(hypotheses=512, in_plane=True))
    policy = jax.jit(make_policy(gds, cfg))
    c = goal.mean(0)
    for deg in (30.0, 200.0):
        rotated = (goal - c) @ _rot_z(deg).T + c + np.array([0.02, -0.01, 0], np.float32)
        a = policy(params, obs, rotated, graph, jax.random.key(1))
        est = np.degrees(np.arctan2(a.rotation[1, 0], a.rotation[0, 0])) % 360
        assert abs(est - deg) < 1.0, (est, deg)
    # Aligned setting: no RANSAC, identity transform.
    noalign = jax.jit(make_policy(gds, PolicyConfig(align=False)))
    a = noalign(params, obs, goal, graph, jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(a.rotation), np.eye(3))
    with pytest.raises(ValueError, match="correspondence"):
        PolicyConfig(correspondence="magic")
    with pytest.raises(ValueError, match="iterations"):
        PolicyConfig(iterations=0)


def test_gt_flow_oracle_places_on_the_goal(scene, nets):
    """flow="gt" (`ffan-gtflow`): the flow is the index-matched goal - obs, so every place is
    the goal position of its pick vertex, whatever the goal's pose; no FlowNet, no alignment."""
    obs, goal, graph = scene
    gds, params, _ = nets
    policy = jax.jit(make_policy(gds, PolicyConfig(flow="gt")))
    c = goal.mean(0)
    rotated = (goal - c) @ _rot_z(120.0).T + c + np.array([0.03, 0.01, 0], np.float32)
    for g in (goal, rotated):
        a = policy(params, obs, g, graph, jax.random.key(0))
        np.testing.assert_allclose(np.asarray(a.flow), g - obs, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(a.rotation), np.eye(3))
        arms = np.asarray(a.arms)
        v = np.asarray(a.pick_vertex)[arms]
        np.testing.assert_allclose(np.asarray(a.place)[arms], g[v], atol=1e-6)
    # The trained FlowNet's parameters play no part.
    spoiled = dict(params, flownet=jax.tree.map(lambda x: x * 0 + 7.0, params["flownet"]))
    a = policy(spoiled, obs, rotated, graph, jax.random.key(0))
    np.testing.assert_allclose(np.asarray(a.flow), rotated - obs, atol=1e-6)
    assert np.asarray(a.arms).any()  # turned by 120 deg, most vertices move over 27 mm
    with pytest.raises(ValueError, match="flow"):
        PolicyConfig(flow="magic")


def test_bad_scenes_are_rejected(scene, nets):
    obs, goal, graph = scene
    gds, params, _ = nets
    policy = make_policy(gds, PolicyConfig(ransac=RansacConfig(hypotheses=64)))
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="both be \\(N, 3\\)"):
        policy(params, obs, goal[:-1], graph, key)
    with pytest.raises(ValueError, match="both be \\(N, 3\\)"):
        jax.jit(policy)(params, obs[None], goal[None], graph, key)
    with pytest.raises(ValueError, match="at least 3 points"):
        policy(params, obs[:0], goal[:0], graph, key)
    bad = goal.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match="goal contains NaN"):
        policy(params, obs, bad, graph, key)
    with pytest.raises(TypeError, match="floating point"):
        policy(params, obs.astype(np.int32), goal.astype(np.int32), graph, key)


def test_rotation_search_recovers_the_pose_with_a_near_aligned_oracle(scene):
    """A FlowNet that is right only within 10 deg of alignment (and returns noise beyond):
    the search must find the candidate near the true angle and refine it to the exact pose,
    whatever the goal's rotation and translation. Bookkeeping of the candidates' frames is what
    this checks: one sign or centre wrong and the angle is off."""
    from ffan_jax.geometry import planar_kabsch
    from ffan_jax.policy import rotation_search

    obs, goal, _ = scene
    obs, goal = jnp.asarray(obs), jnp.asarray(goal)

    def oracle(o, g):
        theta, _ = planar_kabsch(g, o)
        noise = 0.05 * jax.random.normal(jax.random.PRNGKey(0), o.shape)
        return jnp.where(jnp.abs(theta) < jnp.deg2rad(10.0), g - o, noise)

    cfg = PolicyConfig(iterations=1, first_pass="search", ransac=RansacConfig(in_plane=True))
    search = jax.jit(lambda g, k: rotation_search(oracle, obs, g, k, cfg))
    # Re-ranking the best 3 candidates after one re-estimate each keeps the exact pose.
    top = dataclasses.replace(cfg, search_top=3)
    search_top = jax.jit(lambda g, k: rotation_search(oracle, obs, g, k, top))
    cham = dataclasses.replace(cfg, search_score="chamfer")
    search_cham = jax.jit(lambda g, k: rotation_search(oracle, obs, g, k, cham, oracle))
    rng = np.random.default_rng(0)
    for deg in (0.0, 37.0, 100.0, 181.0, 265.0, 359.0):
        a = np.deg2rad(deg)
        t = rng.uniform(-0.03, 0.03, 2)
        c = np.asarray(goal[:, :2].mean(0))
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        g = np.asarray(goal).copy()
        g[:, :2] = (g[:, :2] - c) @ rot.T + c + t
        res = search(jnp.asarray(g, jnp.float32), jax.random.PRNGKey(1))
        r = np.asarray(res.rotation)
        est = np.degrees(np.arctan2(r[1, 0], r[0, 0]))
        assert abs((est - deg + 180.0) % 360.0 - 180.0) < 0.1, (deg, est)
        # Ranked by the Chamfer check instead of the inliers: the same exact pose.
        rc = np.asarray(search_cham(jnp.asarray(g, jnp.float32), jax.random.PRNGKey(1)).rotation)
        estc = np.degrees(np.arctan2(rc[1, 0], rc[0, 0]))
        assert abs((estc - deg + 180.0) % 360.0 - 180.0) < 0.1, (deg, estc)
        r3 = np.asarray(search_top(jnp.asarray(g, jnp.float32), jax.random.PRNGKey(1)).rotation)
        est3 = np.degrees(np.arctan2(r3[1, 0], r3[0, 0]))
        assert abs((est3 - deg + 180.0) % 360.0 - 180.0) < 0.1, (deg, est3)
        # The whole pose, translation included, on the part of the cloth the fold left still.
        still = np.linalg.norm(np.asarray(goal) - np.asarray(obs), axis=-1) < 0.005
        moved = np.asarray(obs) @ r.T + np.asarray(res.translation)
        assert still.mean() > 0.3 and np.abs(moved - g)[still].max() < 0.005, deg


def _search_errors(flow_fn, obs, shape, field, values, degs):
    """{value: [|angle error| deg]}: `rotation_search` with `flow_fn` and PolicyConfig field
    `field` set to each value, on `shape` turned by each of `degs` and moved by (2, -1) cm."""
    from ffan_jax.policy import rotation_search

    base = PolicyConfig(iterations=1, first_pass="search", ransac=RansacConfig(in_plane=True))
    errs = {}
    for value in values:
        cfg = dataclasses.replace(base, **{field: value})
        search = jax.jit(lambda g, k, cfg=cfg: rotation_search(flow_fn, obs, g, k, cfg))
        errs[value] = []
        for deg in degs:
            g = _turned(shape, deg, (0.02, -0.01))
            r = np.asarray(search(jnp.asarray(g), jax.random.PRNGKey(1)).rotation)
            est = np.degrees(np.arctan2(r[1, 0], r[0, 0]))
            errs[value].append(abs((est - deg + 180.0) % 360.0 - 180.0))
    return errs


def test_shape_chamfer_ranking_is_not_fooled_by_a_flownet_that_predicts_stillness(scene):
    """A FlowNet right within 10 deg of alignment that predicts no motion beyond (one that gives
    up on a goal turned wrong): RANSAC's inliers then count the whole cloth at every wrong angle
    and only the part the fold leaves still at the right one, so the inlier ranking picks a
    wrong angle. `search_score="shape-chamfer"` ranks by the Chamfer distance of the predicted
    shape obs + flow to its candidate, which is lowest at the right angle."""
    from ffan_jax.geometry import planar_kabsch

    obs, goal, _ = scene
    obs, goal = jnp.asarray(obs), jnp.asarray(goal)

    def still_beyond(o, g):
        theta, _ = planar_kabsch(g, o)
        return jnp.where(jnp.abs(theta) < jnp.deg2rad(10.0), g - o, jnp.zeros_like(o))

    degs = (37.0, 100.0, 181.0, 265.0)
    errs = _search_errors(
        still_beyond, obs, goal, "search_score", ("inliers", "shape-chamfer"), degs
    )
    assert max(errs["shape-chamfer"]) < 0.1, errs
    assert min(errs["inliers"]) > 5.0, errs


def test_search_first_pass_in_the_policy(scene, nets):
    obs, goal, graph = scene
    graphdefs, params, _ = nets
    bad = [
        dict(first_pass="nope"),
        dict(search_angles=0),
        dict(search_refine=-1),
        dict(search_top=0),
        dict(search_top=30),
        dict(search_score="most"),
    ]
    for kw in bad:
        with pytest.raises(ValueError):
            PolicyConfig(**kw)
    policy = jax.jit(make_policy(graphdefs, PolicyConfig(first_pass="search", search_angles=8)))
    act = policy(params, jnp.asarray(obs), jnp.asarray(goal), graph, jax.random.PRNGKey(0))
    assert act.rotation.shape == (3, 3) and np.isfinite(np.asarray(act.flow)).all()
    # keep_identity: either the search's action unchanged, or the goal as given (identity, and
    # the flow to the unmoved goal).
    kept = jax.jit(
        make_policy(
            graphdefs, PolicyConfig(first_pass="search", search_angles=8, keep_identity=True)
        )
    )(params, jnp.asarray(obs), jnp.asarray(goal), graph, jax.random.PRNGKey(0))
    _, _, flownet = nets
    if np.allclose(np.asarray(kept.rotation), np.eye(3)):
        one = lambda o, g: flownet(graph, o[None], g[None])[0]  # noqa: E731
        want = iterative_flow(one, jnp.asarray(obs), jnp.asarray(goal), 3)  # the config's K
        np.testing.assert_allclose(np.asarray(kept.flow), np.asarray(want), atol=1e-5)
        np.testing.assert_allclose(np.asarray(kept.translation), 0.0)
    else:
        np.testing.assert_allclose(np.asarray(kept.rotation), np.asarray(act.rotation), atol=1e-6)
        np.testing.assert_allclose(np.asarray(kept.flow), np.asarray(act.flow), atol=1e-6)


def test_keep_identity_applies_to_ground_truth_correspondence(scene, nets):
    """FFAN-GT (RANSAC on the ground-truth correspondence) gets the same identity check as
    FFAN: the action is the goal as given (identity, the flow to the unmoved goal) exactly when
    `identity_check` says so for the ground-truth fit, else the fit's action unchanged."""
    from ffan_jax.align.ransac import ransac_align
    from ffan_jax.policy import identity_check

    obs, goal, graph = scene
    graphdefs, params, flownet = nets
    obs, key = jnp.asarray(obs), jax.random.PRNGKey(3)
    one = lambda o, g: flownet(graph, o[None], g[None])[0]  # noqa: E731
    kept = []
    for g in (jnp.asarray(goal), jnp.asarray(_turned(goal, 30.0, (0.01, 0.0)))):
        acts = [
            jax.jit(
                make_policy(
                    graphdefs, PolicyConfig(correspondence="gt", iterations=1, keep_identity=k)
                )
            )(params, obs, g, graph, key)
            for k in (False, True)
        ]
        cfg = PolicyConfig(correspondence="gt", iterations=1)
        res = ransac_align(obs, g - obs, key, cfg.ransac)
        aligned = (g - res.translation) @ res.rotation
        keep, flow_id = identity_check(one, obs, g, aligned, acts[0].flow, 1)
        kept.append(bool(keep))
        if bool(keep):
            np.testing.assert_allclose(np.asarray(acts[1].rotation), np.eye(3), atol=1e-6)
            np.testing.assert_allclose(np.asarray(acts[1].flow), np.asarray(flow_id), atol=1e-5)
        else:
            for a in ("rotation", "translation", "flow"):
                np.testing.assert_allclose(
                    np.asarray(getattr(acts[1], a)), np.asarray(getattr(acts[0], a)), atol=1e-6
                )
    assert kept == [True, False]  # both branches: the goal as given kept, the turned one not


def test_identity_tolerance_drops_a_fit_that_barely_moves_the_goal(scene, nets):
    """`PolicyConfig.identity_tolerance`: a fit that moves the goal by at most the tolerance
    (RMS) is replaced by no alignment, so the action is the unaligned policy's; a larger fit is
    applied exactly as without the tolerance. Either correspondence; a negative one is refused."""
    from ffan_jax.policy import alignment_shift

    obs, goal, graph = scene
    graphdefs, params, _ = nets
    obs, key = jnp.asarray(obs), jax.random.PRNGKey(4)
    np.testing.assert_allclose(  # a pure move's shift is its length
        float(alignment_shift(jnp.asarray(goal), jnp.asarray(_turned(goal, 0.0, (0.003, 0.004))))),
        0.005,
        rtol=1e-5,
    )

    def act(g, **kw):
        return jax.jit(make_policy(graphdefs, PolicyConfig(iterations=1, **kw)))(
            params, obs, g, graph, key
        )

    small = jnp.asarray(_turned(goal, 0.0, (0.0015, 0.0)))  # 1.5 mm: under 3 mm
    big = jnp.asarray(_turned(goal, 20.0, (0.01, 0.0)))
    for corr in ("gt", "estimated"):
        for g in (small, big):
            with_tol = act(g, correspondence=corr, identity_tolerance=0.003)
            without = act(g, correspondence=corr)
            fit = alignment_shift(g, (g - without.translation) @ without.rotation)
            if corr == "gt":  # the ground-truth fit: the 1.5 mm move, or the 20 deg turn
                assert (float(fit) <= 0.003) == (g is small), float(fit)
            ref = act(g, correspondence=corr, align=False) if float(fit) <= 0.003 else without
            for f in ("rotation", "translation", "flow"):
                np.testing.assert_allclose(
                    np.asarray(getattr(with_tol, f)), np.asarray(getattr(ref, f)), atol=1e-5
                )
        # (the randomly initialised FlowNet's estimated fit may land either side)
    with pytest.raises(ValueError, match="identity_tolerance"):
        PolicyConfig(identity_tolerance=-0.001)


def _turned(x, deg, t=(0.0, 0.0)):
    """x (N, 3) turned by deg about its own xy centroid, then moved by t."""
    x = np.asarray(x, np.float32).copy()
    c = x[:, :2].mean(0)
    x[:, :2] = (x[:, :2] - c) @ _rot_z(deg)[:2, :2].T + c + np.asarray(t, np.float32)
    return x


def test_shape_align_recovers_a_small_pose_without_correspondences(scene):
    from ffan_jax.align.shape import shape_align_in_plane

    _, goal, _ = scene
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(goal))  # no index correspondence
    align = jax.jit(shape_align_in_plane)
    for deg, t in ((4.0, (0.01, -0.005)), (-6.0, (0.0, 0.02)), (7.5, (0.02, 0.02)), (0.0, (0, 0))):
        dst = _turned(goal, deg, t)[perm]
        rot, trans = align(jnp.asarray(goal), jnp.asarray(dst))
        est = np.degrees(np.arctan2(float(rot[1, 0]), float(rot[0, 0])))
        assert abs(est - deg) < 0.02, (deg, est)
        moved = np.asarray(goal) @ np.asarray(rot).T + np.asarray(trans)
        assert np.abs(moved - _turned(goal, deg, t)).max() < 1e-3
        # A predicted shape with 3 mm of noise on every point still lands within 0.3 deg.
        noisy = goal + 0.003 * rng.standard_normal(goal.shape).astype(np.float32)
        rot, _ = align(jnp.asarray(noisy), jnp.asarray(dst))
        est = np.degrees(np.arctan2(float(rot[1, 0]), float(rot[0, 0])))
        assert abs(est - deg) < 0.3, (deg, est)
    for bad in (dict(steps=2), dict(max_deg=0.0), dict(sigma=-1.0)):
        with pytest.raises(ValueError):
            shape_align_in_plane(jnp.asarray(goal), jnp.asarray(goal), **bad)


def test_kernel_field_matches_the_pairwise_correlation(scene):
    """The grid field's correlation is the pairwise sum's to within 0.5% (128 nodes) on a fold
    4 cm tall, points padded out of either cloud count in neither, and the grid's fit lands
    where the exact one does, on the same poses as above, with padded clouds."""
    from ffan_jax.align.shape import kernel_correlation, kernel_field, shape_align_in_plane

    _, goal, _ = scene
    rng = np.random.default_rng(1)
    goal = goal - goal.mean(0) * np.array([1.0, 1.0, 0.0], np.float32)
    layered = goal.copy()
    layered[goal[:, 0] > 0.05, 2] += 0.006  # a second layer's height on part of the cloth
    src, dst = jnp.asarray(goal), jnp.asarray(_turned(layered, 5.0))
    z = jnp.concatenate([src[:, 2], dst[:, 2]])
    radius = jnp.max(jnp.linalg.norm(jnp.concatenate([src, dst])[:, :2], axis=-1))
    for sigma in (0.01, 0.02):
        exact = float(kernel_correlation(src, dst, sigma))
        corr = kernel_field(dst, sigma, 128, radius, (z.min(), z.max()))
        assert abs(float(corr(src)) / exact - 1.0) < 5e-3, (sigma, float(corr(src)), exact)
        w = jnp.asarray(rng.uniform(size=len(goal)).astype(np.float32))
        exact_w = float(kernel_correlation(src, dst, sigma, weights=w))
        assert abs(float(corr(src, w)) / exact_w - 1.0) < 5e-3
    # Padding: garbage rows masked out change nothing.
    pad = jnp.concatenate([dst, jnp.full((7, 3), 5.0)])
    mask = jnp.arange(len(pad)) < len(dst)
    padded = kernel_field(pad, 0.01, 128, radius, (z.min(), z.max()), mask)
    plain = kernel_field(dst, 0.01, 128, radius, (z.min(), z.max()))
    np.testing.assert_allclose(float(padded(src)), float(plain(src)), rtol=1e-5)
    align = jax.jit(shape_align_in_plane, static_argnames="grid")
    perm = rng.permutation(len(goal))
    src_pad = jnp.concatenate([src, jnp.full((5, 3), -3.0)])
    src_mask = jnp.arange(len(src_pad)) < len(src)
    for deg, t in ((4.0, (0.01, -0.005)), (-6.0, (0.0, 0.02)), (7.5, (0.02, 0.02))):
        d = jnp.concatenate([jnp.asarray(_turned(goal, deg, t)[perm]), jnp.full((3, 3), 4.0)])
        d_mask = jnp.arange(len(d)) < len(goal)
        ests = []
        for grid in (0, 128):
            rot, trans = align(src_pad, d, src_mask=src_mask, dst_mask=d_mask, grid=grid)
            ests.append(np.degrees(np.arctan2(float(rot[1, 0]), float(rot[0, 0]))))
        # (on this 10 x 10 mesh of 3 cm spacing, sparse for a 1 cm kernel: within 0.15 deg)
        assert abs(ests[1] - deg) < 0.15 and abs(ests[1] - ests[0]) < 0.15, (deg, ests)
    with pytest.raises(ValueError, match="grid"):
        shape_align_in_plane(src, src, grid=4)
    with pytest.raises(ValueError, match="nodes >= 8"):
        kernel_field(dst, 0.01, 4, radius, (z.min(), z.max()))
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        kernel_field(dst[:, :2], 0.01, 32, radius, (z.min(), z.max()))
    # `ffan bench shape`'s rows: the exact one first, the grid's ratio to it, the angle found.
    from ffan_jax.align.bench import bench_shape

    rows = bench_shape(n=400, grids=(128,), repeats=1)
    assert [r["grid"] for r in rows] == [0, 128] and rows[0]["ratio_to_exact"] == 1.0
    assert all(abs(r["angle_deg"] - 4.0) < 0.1 for r in rows), rows
    assert abs(rows[1]["correlation_rel_error"]) < 0.005
    with pytest.raises(ValueError, match="grids >= 8"):
        bench_shape(n=64, grids=(4,))
    with pytest.raises(ValueError, match="shape_grid"):
        PolicyConfig(shape_grid=3)


def test_shape_refine_corrects_what_a_rotation_blind_flownet_cannot(scene):
    """An oracle FlowNet that always returns the flow to the unrotated goal shape, whatever small
    rotation the goal it is given has: RANSAC on its flow cannot see a residual rotation, the
    shape registration of obs + flow to the aligned goal can."""
    from ffan_jax.align.ransac import ransac_align
    from ffan_jax.policy import shape_refine

    obs, goal, _ = scene
    obs, goal = jnp.asarray(obs), jnp.asarray(goal)

    def blind(o, g):
        return goal - o

    deg = 25.0
    g = jnp.asarray(_turned(goal, deg, (0.02, -0.01)))
    # The first pass got the angle 4 deg wrong (and the translation with it).
    off = jnp.asarray(_turned(goal, deg - 4.0, (0.02, -0.01)))
    first = ransac_align(obs, off - obs, jax.random.PRNGKey(0), RansacConfig(in_plane=True))
    for rounds in (0, 1, 2):
        cfg = PolicyConfig(iterations=1, shape_rounds=rounds)
        res = jax.jit(lambda r, cfg=cfg: shape_refine(blind, obs, g, r, cfg))(first)
        r = np.asarray(res.rotation)
        est = np.degrees(np.arctan2(r[1, 0], r[0, 0]))
        if rounds == 0:
            assert abs(est - (deg - 4.0)) < 0.1  # unchanged: the first pass's error
        else:
            assert abs(est - deg) < 0.05, (rounds, est)
            moved = np.asarray(goal) @ r.T + np.asarray(res.translation)
            assert np.abs(moved - np.asarray(g)).max() < 1e-3
    for bad in (dict(shape_rounds=-1), dict(shape_sigma=0.0), dict(shape_max_deg=0.0)):
        with pytest.raises(ValueError):
            PolicyConfig(**bad)


def test_identity_check_keeps_an_aligned_goal_and_not_a_turned_one(scene):
    """A rotation-blind oracle FlowNet (the flow to the unrotated goal shape, whatever goal it is
    given): for the unrotated goal against a wrong half turn, the goal as given is kept; for a
    goal turned by 25 deg against its correct alignment, it is not."""
    from ffan_jax.policy import identity_check

    obs, goal, _ = scene
    obs, goal = jnp.asarray(obs), jnp.asarray(goal)

    def blind(o, g):
        return goal - o

    check = jax.jit(lambda g, ga: identity_check(blind, obs, g, ga, blind(obs, ga), 1))
    half_turn = jnp.asarray(_turned(goal, 180.0))
    keep, flow_id = check(goal, half_turn)
    assert bool(keep)
    np.testing.assert_allclose(np.asarray(flow_id), np.asarray(goal - obs), atol=1e-6)
    turned = jnp.asarray(_turned(goal, 25.0, (0.02, -0.01)))
    keep, _ = check(turned, goal)  # the fit's aligned goal is the unrotated one
    assert not bool(keep)


def _half_fold(obs):
    """obs (N, 3) folded in half across its centroid's x: (centroid, the moved vertices'
    mask, the folded cloud, its moved half lifted 4 mm)."""
    c = obs.mean(0)
    moved = obs[:, 0] > c[0]
    fold = obs.copy()
    fold[moved, 0] = 2 * c[0] - fold[moved, 0]
    fold[moved, 2] += 0.004
    return c, moved, fold


def test_shape_static_registers_the_part_the_fold_leaves_in_place(scene):
    """A half fold whose predicted shape has its folded half turned 3 deg off (the bias of the
    big folds, docs/models.md): registering the whole predicted shape inherits part of that
    error; registering only the vertices whose predicted flow is small (`shape_static`), the
    half the fold leaves in place, does not."""
    from ffan_jax.align.ransac import ransac_align
    from ffan_jax.policy import shape_refine

    obs = jnp.asarray(scene[0])
    c, moved, fold = _half_fold(np.asarray(obs))
    # The predicted shape: the folded half turned by a further 3 deg about the fold line.
    pred = fold.copy()
    hinge = np.array([c[0], c[1], 0.0], np.float32)
    pred[moved] = (fold[moved] - hinge) @ _rot_z(3.0).T + hinge

    def biased(o, g):  # rotation-blind too: the same shape whatever goal it is given
        return jnp.asarray(pred) - o

    deg = 30.0
    g = jnp.asarray(_turned(fold, deg, (0.01, 0.0)))
    off = jnp.asarray(_turned(fold, deg - 2.0, (0.01, 0.0)))
    first = ransac_align(obs, off - obs, jax.random.PRNGKey(0), RansacConfig(in_plane=True))

    def error(static):
        cfg = PolicyConfig(iterations=1, shape_rounds=2, shape_static=static)
        r = np.asarray(jax.jit(lambda x: shape_refine(biased, obs, g, x, cfg))(first).rotation)
        return abs(np.degrees(np.arctan2(r[1, 0], r[0, 0])) - deg)

    whole, still = error(0.0), error(0.01)
    assert whole > 0.5, whole
    assert still < 0.3, still
    # Fewer than a tenth of the vertices still (every one predicted 5 cm away): the whole cloth.
    pred = pred + np.array([0.05, 0.0, 0.0], np.float32)
    assert error(0.01) == pytest.approx(error(0.0), abs=1e-4)
    with pytest.raises(ValueError, match="shape_static"):
        PolicyConfig(shape_static=-0.01)


def test_shape_guard_undoes_rounds_that_pull_a_correct_fit_off(scene):
    """A FlowNet whose predicted shape is a half fold with its folded half turned 5 deg off,
    and further off the further the goal it is given is turned from the true pose (as a real
    FlowNet's shape degrades away from alignment). From a correct first fit, the unguarded
    shape rounds follow the biased shape away; `shape_guard` sees the predicted shape's
    Chamfer distance grow and returns the first fit."""
    from ffan_jax.align.ransac import ransac_align
    from ffan_jax.geometry import fit_rigid
    from ffan_jax.policy import shape_refine

    obs = jnp.asarray(scene[0])
    _, moved, fold = _half_fold(np.asarray(obs))
    fold_j, m = jnp.asarray(fold), jnp.asarray(moved)

    def degrading(o, g):
        r, _ = fit_rigid(fold_j, g, in_plane=True)  # how far g is turned from the true pose
        a = jnp.radians(5.0 + 4.0 * jnp.abs(jnp.degrees(jnp.arctan2(r[1, 0], r[0, 0]))))
        cm = jnp.sum(jnp.where(m[:, None], g, 0.0), 0) / jnp.sum(m)
        rz = jnp.array([[jnp.cos(a), -jnp.sin(a), 0.0], [jnp.sin(a), jnp.cos(a), 0.0], [0, 0, 1]])
        return jnp.where(m[:, None], (g - cm) @ rz.T + cm, g) - o

    deg = 30.0
    g = jnp.asarray(_turned(fold, deg, (0.01, 0.0)))
    first = ransac_align(obs, g - obs, jax.random.PRNGKey(0), RansacConfig(in_plane=True))

    def error(guard):
        cfg = PolicyConfig(iterations=1, shape_rounds=2, shape_guard=guard)
        r = np.asarray(jax.jit(lambda x: shape_refine(degrading, obs, g, x, cfg))(first).rotation)
        return abs(np.degrees(np.arctan2(r[1, 0], r[0, 0])) - deg)

    assert error(False) > 0.3, error(False)
    assert error(True) < 0.05, error(True)


def test_shape_rounds_in_the_policy(scene, nets):
    obs, goal, graph = scene
    graphdefs, params, _ = nets
    for fp in ("flow", "search"):
        cfg = PolicyConfig(first_pass=fp, search_angles=4, shape_rounds=1)
        policy = jax.jit(make_policy(graphdefs, cfg))
        act = policy(params, jnp.asarray(obs), jnp.asarray(goal), graph, jax.random.PRNGKey(0))
        r = np.asarray(act.rotation)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-5)
        assert np.isfinite(np.asarray(act.flow)).all()


def test_box_placement_finds_a_fold_that_moves_the_centroid(scene):
    """A triangle fold (half the cloth over the diagonal) moves the centroid by a third of the
    half-diagonal, but keeps the bounding box. With an oracle FlowNet that is right only near
    the true pose (within 10 deg and 1.5 cm), a search that puts each candidate's centroid on
    the observation's never gets near, and one that also lines up the bounding boxes
    (`search_place="box"`) recovers the angle."""
    from ffan_jax.geometry import planar_kabsch
    from ffan_jax.policy.alignment import _placements

    obs = jnp.asarray(scene[0])
    c = obs[:, :2].mean(0)
    d = obs[:, :2] - c
    over = d.sum(-1) > 1e-6  # the half beyond the diagonal x + y = 0, folded onto the other
    folded = jnp.where(over[:, None], c - d[:, ::-1], obs[:, :2])
    true = jnp.concatenate([folded, jnp.where(over, 0.0054, 0.0)[:, None] + obs[:, 2:]], -1)
    assert float(jnp.linalg.norm(true[:, :2].mean(0) - c)) > 0.03  # the centroid moved

    def oracle(o, g):
        theta, t = planar_kabsch(true, g)
        ct = true[:, :2].mean(0)
        rot = jnp.array([[jnp.cos(theta), -jnp.sin(theta)], [jnp.sin(theta), jnp.cos(theta)]])
        near = (jnp.abs(theta) < jnp.deg2rad(10.0)) & (jnp.linalg.norm(rot @ ct + t - ct) < 0.015)
        noise = 0.05 * jax.random.normal(jax.random.PRNGKey(0), o.shape)
        return jnp.where(near, g - o, noise)

    degs = (0.0, 37.0, 100.0, 181.0, 265.0)
    errs = _search_errors(oracle, obs, true, "search_place", ("centroid", "box"), degs)
    assert max(errs["box"]) < 0.1, errs
    assert min(errs["centroid"]) > 1.0, errs
    # The placements: the centroid first, then the bounding-box ones.
    for place, n in (("centroid", 1), ("box", 2), ("edges", 6), ("outline", 10)):
        s = np.asarray(_placements(true, obs, place))
        assert s.shape == (n, 3) and np.allclose(s[0, :2], true[:, :2].mean(0) - c, atol=1e-6)
    with pytest.raises(ValueError, match="search_place"):
        PolicyConfig(search_place="corner")


def test_cli_search_places_match_the_policy():
    from ffan_jax import policy
    from ffan_jax.cli import common

    assert tuple(common.SEARCH_PLACES) == policy.SEARCH_PLACES
    assert tuple(common.SEARCH_SCORES) == policy.SEARCH_SCORES
    assert tuple(common.FLOW_AVERAGES) == tuple(policy.FLOW_AVERAGES)


def test_policy_bench_times_the_single_call_alone_when_asked():
    """`ffan bench policy --policy-batch 0`: the single jitted call only (a search with many
    candidates under vmap would multiply its memory by the batch); bad sizes raise."""
    from ffan_jax.eval.bench import bench_policy

    res = bench_policy(hypotheses=64, batch=0, repeats=2)
    assert res["call_ms_median"] > 0 and len(res["call_ms_all"]) == 2
    assert res["batch_ms_median"] is None and res["map_scenes_per_second"] is None
    assert res["scenes_per_second_single"] == pytest.approx(1e3 / res["call_ms_median"])
    for bad in ({"batch": -1}, {"repeats": 0}):
        with pytest.raises(ValueError, match="need batch"):
            bench_policy(hypotheses=64, **bad)


def _turned_about(x, deg, centre):
    """x (N, 3) turned by deg in-plane about centre (2,)."""
    x = np.asarray(x, np.float32).copy()
    x[:, :2] = (x[:, :2] - centre) @ _rot_z(deg)[:2, :2].T + centre
    return x


def test_turn_averaged_second_pass_is_equivariant_to_the_turns(scene, nets):
    """With turns=2 the second pass gives the same picks, and the flow turned along, when the
    whole scene is turned by a half turn; the single pass (turns=1) does not, for these
    untrained networks (the test would pass vacuously if it did). turns=4: quarter turns too."""
    obs, goal, graph = scene
    gds, params, _ = nets
    c = obs[:, :2].mean(0)
    key = jax.random.key(0)
    moved = {}
    for turns in (1, 2, 4):
        policy = jax.jit(make_policy(gds, PolicyConfig(align=False, iterations=1, turns=turns)))
        a = policy(params, obs, goal, graph, key)
        for deg in (180.0, 90.0):
            b = policy(params, _turned_about(obs, deg, c), _turned_about(goal, deg, c), graph, key)
            flow_back = np.asarray(b.flow) @ _rot_z(deg)  # rows turned by -deg
            moved[turns, deg] = float(np.abs(flow_back - np.asarray(a.flow)).max())
            if turns > 1 and (deg == 180.0 or turns == 4):
                np.testing.assert_array_equal(np.asarray(b.pick_vertex), np.asarray(a.pick_vertex))
                assert moved[turns, deg] < 1e-5
    assert moved[1, 180.0] > 1e-3  # the networks alone are not equivariant
    with pytest.raises(ValueError, match="turns"):
        PolicyConfig(turns=0)


def _mapper(obs):
    """x (N, 3) -> x mapped in-plane by the 2 x 2 matrix m about obs's xy centroid."""
    c = np.asarray(obs)[:, :2].mean(0)

    def mapped(x, m):
        return np.concatenate([(x[:, :2] - c) @ np.asarray(m).T + c, x[:, 2:]], -1)

    return mapped


def test_flow_average_mesh_makes_the_flow_equivariant_to_the_mesh_symmetries(scene, nets):
    """flow_average="mesh": the scene mapped by each of the mesh's symmetries (half turn, the
    reflections across x = y and x = -y, about obs's centroid) gives the flow mapped along; the
    single pass does not for these untrained networks. The maps keep the flat mesh's edges
    (as undirected vectors) and a quarter turn does not: that is why they, and not the square's
    other symmetries, are the ones averaged over."""
    from ffan_jax.policy import FLOW_AVERAGES
    from ffan_jax.sim import ClothConfig, ClothSim

    obs, goal, graph = scene
    gds, params, _ = nets
    key = jax.random.key(0)
    mapped = _mapper(obs)

    moved = {}
    for avg in ("none", "mesh"):
        cfg = PolicyConfig(align=False, iterations=1, flow_average=avg)
        policy = jax.jit(make_policy(gds, cfg))
        a = np.asarray(policy(params, obs, goal, graph, key).flow)
        for i, m in enumerate(FLOW_AVERAGES["mesh"][1:]):
            b = policy(params, mapped(obs, m), mapped(goal, m), graph, key)
            back = np.asarray(b.flow).copy()
            back[:, :2] = back[:, :2] @ np.asarray(m)  # each map is orthogonal: M^-1 = M^T
            moved[avg, i] = float(np.abs(back - a).max())
    assert max(moved["mesh", i] for i in range(3)) < 1e-5, moved
    assert min(moved["none", i] for i in range(3)) > 1e-3, moved  # not equivariant alone

    sim = ClothSim(ClothConfig(grid=GRID))
    flat = sim.positions()[:, :2]
    edges = np.asarray(sim.edges)
    sim.close()

    def edge_set(xy):
        d = xy[edges[:, 1]] - xy[edges[:, 0]]
        d = np.where((d[:, :1] < -1e-9) | ((np.abs(d[:, :1]) < 1e-9) & (d[:, 1:] < 0)), -d, d)
        return {tuple(np.round(v * 1e5).astype(int)) for v in d}

    base = edge_set(flat)
    for m in FLOW_AVERAGES["mesh"]:
        assert edge_set(flat @ np.asarray(m).T) == base
    quarter = np.array([[0.0, -1.0], [1.0, 0.0]])
    assert edge_set(flat @ quarter.T) != base
    with pytest.raises(ValueError, match="flow_average"):
        PolicyConfig(flow_average="quarter")


def test_pick_average_mesh_makes_the_picks_equivariant_to_the_mesh_symmetries(scene, nets):
    """pick_average="mesh" (with the flow averaged too): the scene mapped by each of the mesh's
    symmetries gives the same pick vertices, and so the pick and place points mapped along;
    the PickNets alone do not (untrained here: their logits move with the map, which is
    checked on the logits, so the test is not vacuous where the argmax happens to agree)."""
    from ffan_jax.models.picknet import picknet1_features
    from ffan_jax.policy import FLOW_AVERAGES, map_averaged

    obs, goal, graph = scene
    gds, params, _ = nets
    key = jax.random.key(0)
    mapped = _mapper(obs)

    cfg = PolicyConfig(
        align=False,
        iterations=1,
        flow_average="mesh",
        pick_average="mesh",
        min_action=0.0,  # untrained flows are short: keep both arms, so every pick is compared
        min_pick_separation=0.0,
    )
    policy = jax.jit(make_policy(gds, cfg))
    a = policy(params, obs, goal, graph, key)
    for m in FLOW_AVERAGES["mesh"][1:]:
        b = policy(params, mapped(obs, m), mapped(goal, m), graph, key)
        np.testing.assert_array_equal(np.asarray(b.pick_vertex), np.asarray(a.pick_vertex))
        active = np.asarray(a.arms)
        np.testing.assert_allclose(
            np.asarray(b.pick)[active], mapped(np.asarray(a.pick)[active], m), atol=1e-5
        )
        np.testing.assert_allclose(
            np.asarray(b.place)[active], mapped(np.asarray(a.place)[active], m), atol=1e-4
        )

    # The logits of one PickNet pass move with the map; their mean over the maps does not.
    picknets = nnx.merge(gds["picknet"], params["picknet"])
    flow = jnp.asarray(a.flow)

    def logits1(o, f, _):
        return picknets["picknet1"].logits(graph, picknet1_features(o[None], f[None]))[0]

    maps = FLOW_AVERAGES["mesh"]
    single, averaged = [], []
    for m in maps:
        o = jnp.asarray(mapped(np.asarray(obs), m))
        f = flow.at[:, :2].set(flow[:, :2] @ jnp.asarray(m, jnp.float32).T)
        single.append(np.asarray(logits1(o, f, None)))
        averaged.append(np.asarray(map_averaged(logits1, o, maps)(f)))
    assert max(np.abs(x - single[0]).max() for x in single[1:]) > 1e-3
    assert max(np.abs(x - averaged[0]).max() for x in averaged[1:]) < 1e-4
    assert np.asarray(a.arms).all()
    with pytest.raises(ValueError, match="pick_average"):
        PolicyConfig(pick_average="quarter")


def test_pick_combine_best_keeps_the_surest_maps_picks(scene, nets):
    """pick_combine="best": the picks are one mapped scene's own argmax pair, from the map on
    which PickNet's log-likelihood of that pair is largest; that makes them equivariant to the
    mesh's symmetries (the maps form a group, so a mapped scene has the same candidates).
    With the identity map alone it is the plain single pass."""
    from ffan_jax.models.picknet import picknet1_features, picknet2_features
    from ffan_jax.policy import FLOW_AVERAGES

    obs, goal, graph = scene
    gds, params, _ = nets
    key = jax.random.key(0)
    mapped = _mapper(obs)
    loose = dict(align=False, iterations=1, min_action=0.0, min_pick_separation=0.0)

    plain = jax.jit(make_policy(gds, PolicyConfig(**loose)))(params, obs, goal, graph, key)
    alone = jax.jit(make_policy(gds, PolicyConfig(**loose, pick_combine="best")))(
        params, obs, goal, graph, key
    )
    np.testing.assert_array_equal(np.asarray(alone.pick_vertex), np.asarray(plain.pick_vertex))

    cfg = PolicyConfig(**loose, flow_average="mesh", pick_average="mesh", pick_combine="best")
    policy = jax.jit(make_policy(gds, cfg))
    a = policy(params, obs, goal, graph, key)

    # Each map's own pair and its score, by hand.
    picknets = nnx.merge(gds["picknet"], params["picknet"])
    flow = np.asarray(a.flow)
    pairs, scores = [], []
    for m in FLOW_AVERAGES["mesh"]:
        o = jnp.asarray(mapped(np.asarray(obs), m))
        f = jnp.asarray(flow).at[:, :2].set(jnp.asarray(flow[:, :2] @ np.asarray(m).T))
        l1 = picknets["picknet1"].logits(graph, picknet1_features(o[None], f[None]))[0]
        v1 = int(jnp.argmax(l1))
        f2 = picknet2_features(o[None], f[None], o[v1][None], cfg.gaussian_sigma)
        l2 = picknets["picknet2"].logits(graph, f2)[0]
        v2 = int(jnp.argmax(l2))
        pairs.append((v1, v2))
        scores.append(float(jax.nn.log_sigmoid(l1[v1]) + jax.nn.log_sigmoid(l2[v2])))
    assert len(set(pairs)) > 1, pairs  # the maps disagree, so the choice is not vacuous
    assert tuple(np.asarray(a.pick_vertex).tolist()) == pairs[int(np.argmax(scores))]

    for m in FLOW_AVERAGES["mesh"][1:]:
        b = policy(params, mapped(obs, m), mapped(goal, m), graph, key)
        np.testing.assert_array_equal(np.asarray(b.pick_vertex), np.asarray(a.pick_vertex))
    with pytest.raises(ValueError, match="pick_combine"):
        PolicyConfig(pick_combine="max")
