"""Camera input (issue 17, its foundations): a depth image to the cloth's cloud, graphs over
clouds with no mesh, and training labels carried on the mesh's surface."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ffan_jax.geometry import carry_on_triangles, closest_on_triangles, grid_triangles
from ffan_jax.models.gat import GATEncoder
from ffan_jax.models.graphs import neighbour_edges, neighbour_graph
from ffan_jax.sim.cloth import ClothConfig, ClothSim
from ffan_jax.sim.observe import CloudConfig, depth_to_cloud, farthest_points, observe, pad_cloud

GRID = 12


@pytest.fixture(scope="module")
def sim():
    s = ClothSim(ClothConfig(grid=GRID))
    yield s
    s.close()


def test_a_rendered_cloth_deprojects_onto_its_mesh(sim):
    """Segmentation and deprojection round trip: every point of the flat cloth's cloud lies
    within 2 mm of the mesh surface, and after a fold the seen points lie on it too."""
    sim.reset()
    tri = grid_triangles(GRID)
    for cfg in (CloudConfig(), CloudConfig(image_size=96, downsample="voxel", voxel=0.008)):
        pts = observe(sim, cfg)
        assert 100 <= len(pts) <= cfg.max_points and pts.dtype == np.float32
        _, _, dist = closest_on_triangles(pts, sim.positions(), tri)
        assert dist.max() < 0.002
        # The cloud covers the cloth: every vertex has a point within two mesh spacings.
        cover = np.linalg.norm(sim.positions()[:, None] - pts[None], axis=-1).min(1)
        assert cover.max() < 2 * sim.cfg.spacing
    p = sim.positions()
    c = GRID - 1
    sim.pick_and_place(
        np.array([p[0], p[c]]), np.array([p[0] + [0.05, 0.06, 0], p[c] + [-0.05, 0.06, 0]])
    )
    pts = observe(sim, CloudConfig(image_size=96))
    _, _, dist = closest_on_triangles(pts, sim.positions(), tri)
    assert np.median(dist) < 0.001 and dist.max() < 0.005


def test_bad_depth_images_are_refused_naming_what_is_wrong(sim):
    cam = sim.camera(64)
    with pytest.raises(ValueError, match="no cloth in view: 0 points"):
        depth_to_cloud(np.zeros((64, 64)), cam)
    few = np.zeros((64, 64))
    few[30, 30:35] = 0.64
    with pytest.raises(ValueError, match="no cloth in view: 5 points"):
        depth_to_cloud(few, cam)
    sim.reset()
    depth = sim.render_depth(64)
    bad = depth.copy()
    bad[10, 10] = np.nan
    with pytest.raises(ValueError, match="1 NaN or inf depths"):
        depth_to_cloud(bad, cam, surface_offset=sim.cfg.radius)
    kept = depth_to_cloud(bad, cam, CloudConfig(nan="drop"), surface_offset=sim.cfg.radius)
    assert np.isfinite(kept).all()
    with pytest.raises(ValueError, match="must be \\(64, 64\\)"):
        depth_to_cloud(depth[:32], cam)
    with pytest.raises(ValueError, match="need an rng"):
        depth_to_cloud(depth, cam, CloudConfig(depth_noise=0.001))
    pts = depth_to_cloud(depth, cam, surface_offset=sim.cfg.radius)
    with pytest.raises(ValueError, match=f"a cloud of {len(pts)} points does not fit"):
        pad_cloud(pts, len(pts) - 1)
    noisy = depth_to_cloud(
        depth,
        cam,
        CloudConfig(depth_noise=0.001, dropout=0.3),
        surface_offset=sim.cfg.radius,
        rng=np.random.default_rng(0),
    )
    assert len(noisy) < len(pts) and np.isfinite(noisy).all()


def test_a_cloth_running_out_of_view_is_seen_at_the_image_border(sim):
    """`border_pixels` counts the cloth pixels on a depth image's outermost rows and columns:
    none for the flat cloth in the middle of the table, some when it is moved 20 cm aside (its
    far side out of the camera's 27 cm half-width), and the closed loop's `CameraViews`
    records them for every state it renders."""
    from ffan_jax.eval.closed_loop import CameraViews
    from ffan_jax.sim.observe import border_pixels

    sim.reset()
    flat = sim.positions()
    cam = sim.camera(64)
    assert border_pixels(sim.render_depth(64), cam, surface_offset=sim.cfg.radius) == 0
    aside = flat + [0.2, 0.0, 0.0]
    sim.reset(aside)
    depth = sim.render_depth(64)
    cut = border_pixels(depth, cam, surface_offset=sim.cfg.radius)
    assert 5 <= cut <= 64  # part of one column of the image
    nan = depth.copy()
    nan[0, 0] = np.nan
    assert border_pixels(nan, cam, surface_offset=sim.cfg.radius) == cut
    with pytest.raises(ValueError, match="must be \\(64, 64\\)"):
        border_pixels(depth[:, :40], cam)
    views = CameraViews(sim.cfg, CloudConfig())
    views.clouds(np.stack([flat, aside]).astype(np.float32))
    assert views.border == [0, cut]
    # A camera higher than the renderer's default far plane (0.87 m) still sees the table as
    # table: the cloth moved aside is in its view, and its cloud lies on the cloth.
    high = ClothSim(dataclasses.replace(sim.cfg, camera_height=1.1))
    try:
        high.reset(aside)
        far = high.render_depth(108)
        assert border_pixels(far, high.camera(108), surface_offset=high.cfg.radius) == 0
        pts = observe(high, CloudConfig(image_size=108))
        _, _, dist = closest_on_triangles(pts, high.positions(), grid_triangles(GRID))
        assert len(pts) >= 100 and dist.max() < 0.002
    finally:
        high.close()


def test_farthest_points_spread_over_the_cloud():
    rng = np.random.default_rng(0)
    p = rng.uniform(size=(500, 3))
    idx = farthest_points(p, 50)
    assert len(set(idx.tolist())) == 50 and (farthest_points(p, 50) == idx).all()
    d = np.linalg.norm(p[:, None] - p[idx][None], axis=-1).min(1)
    rand = np.linalg.norm(p[:, None] - p[rng.choice(500, 50, replace=False)][None], axis=-1)
    assert d.max() < rand.min(1).max()  # FPS covers the cloud better than a random draw


def test_neighbour_graphs_do_not_depend_on_the_padding():
    """The real points' edges, and a GAT encoder's output on them, are the same whatever the
    padded size; padded points only have loops; the radius caps the edges' length."""
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.1, 0.1, size=(40, 3)).astype(np.float32)
    enc = GATEncoder(3, 16, 2, 2, rngs=nnx.Rngs(0))
    outs, edge_sets = [], []
    for size in (48, 80):
        padded, mask = pad_cloud(pts, size)
        g = jax.jit(neighbour_graph, static_argnums=(2,))(padded, mask, 6)
        s, r = np.asarray(g.senders), np.asarray(g.receivers)
        assert len(s) == size * 6 and int(g.n_edge[0]) == size * 6
        assert (s[r >= 40] == r[r >= 40]).all()  # padded points: loops only
        assert (s[r < 40] < 40).all()
        edge_sets.append({(int(a), int(b)) for a, b in zip(s, r, strict=True) if b < 40})
        outs.append(np.asarray(enc(g, jnp.asarray(padded), jnp.asarray(mask, jnp.float32)))[:40])
    assert edge_sets[0] == edge_sets[1]
    np.testing.assert_allclose(outs[0], outs[1], atol=1e-6)
    padded, mask = pad_cloud(pts, 48)
    s, r = (np.asarray(x) for x in neighbour_edges(jnp.asarray(padded), jnp.asarray(mask), 6, 0.03))
    length = np.linalg.norm(padded[s] - padded[r], axis=1)
    assert (length <= 0.03 + 1e-6).all() and (s != r).any() and (s == r).any()


def test_surface_labels_equal_the_mesh_flow_at_vertices(sim):
    """A point's label is where the material under it is in the goal state: at the vertices
    that is the mesh's own flow, and between them the interpolated one."""
    sim.reset()
    obs = sim.positions().copy()
    p = obs
    sim.pick_and_place(
        np.array([p[0], p[GRID - 1]]),
        np.array([p[0] + [0.06, 0.0, 0], p[GRID - 1] + [0.06, 0.0, 0]]),
    )
    goal = sim.positions().copy()
    tri = grid_triangles(GRID)
    t, w, d = closest_on_triangles(obs, obs, tri)
    assert d.max() < 1e-9
    np.testing.assert_allclose(carry_on_triangles(tri, t, w, goal), goal, atol=1e-9)
    # A point midway along a mesh edge carries to the midpoint of that edge in the goal.
    mid = 0.5 * (obs[0] + obs[1])
    t, w, _ = closest_on_triangles(mid[None], obs, tri)
    np.testing.assert_allclose(
        carry_on_triangles(tri, t, w, goal)[0], 0.5 * (goal[0] + goal[1]), atol=1e-9
    )


@pytest.mark.parametrize(
    "extra", [{}, {"refine_neighbours": 4}, {"cross_blocks": 1}], ids=["plain", "refine", "blocks"]
)
def test_flow_for_a_camera_goal_ignores_its_point_order_and_size(extra):
    """FlowNet with the goal on its own graph: relabelling the goal's points by a random
    permutation changes the observation's flow by at most 1e-5 m, and observation and goal
    of different sizes run in one jitted function; also with a local refinement
    (`refine_neighbours`) or a second round of matching (`cross_blocks`), their parameters
    made random (their last layers start at zero)."""
    from ffan_jax.models import create_model
    from ffan_jax.models.graphs import batch_neighbour_graph

    rng = np.random.default_rng(2)
    model_cfg = {"width": 32, "heads": 4, "edge_features": True, **extra}
    net = create_model("flownet", model_cfg, seed=0)
    gd, params = nnx.split(net)
    if extra:
        params = jax.tree.map(
            lambda x: x + 0.1 * jnp.asarray(rng.standard_normal(x.shape), x.dtype), params
        )

    @jax.jit
    def flow(params, obs, obs_mask, goal, goal_mask):
        model = nnx.merge(gd, params)
        go = batch_neighbour_graph(obs, obs_mask, 6)
        gg = batch_neighbour_graph(goal, goal_mask, 6)
        return model(go, obs, goal, obs_mask.astype(jnp.float32), gg, goal_mask.astype(jnp.float32))

    obs_pts = rng.uniform(-0.1, 0.1, (30, 3)).astype(np.float32)
    goal_pts = rng.uniform(-0.1, 0.1, (45, 3)).astype(np.float32)
    o, om = pad_cloud(obs_pts, 32)
    g, gm = pad_cloud(goal_pts, 48)
    base = np.asarray(flow(params, o[None], om[None], g[None], gm[None]))[0]
    assert base.shape == (32, 3) and np.isfinite(base).all() and (base[30:] == 0).all()
    perm = rng.permutation(45)
    g2, gm2 = pad_cloud(goal_pts[perm], 48)
    moved = np.asarray(flow(params, o[None], om[None], g2[None], gm2[None]))[0]
    assert np.abs(moved - base).max() <= 1e-5
    # Another goal size: the same function, compiled for its shapes.
    g3, gm3 = pad_cloud(goal_pts[:40], 64)
    assert np.asarray(flow(params, o[None], om[None], g3[None], gm3[None])).shape == (1, 32, 3)


def test_camera_samples_label_each_seen_point_with_its_materials_flow(sim):
    """A goal that is the flat cloth moved by 2 cm along x: every observed point's label is
    that move; after a real fold, the labels of the points on the folded corner go where the
    corner went."""
    from ffan_jax.data.camera import camera_sample

    sim.reset()
    obs_mesh = sim.positions().copy()
    depth = sim.render_depth(64)
    cam = sim.camera(64)
    shifted = obs_mesh + np.array([0.02, 0.0, 0.0])
    out = camera_sample(depth, depth, obs_mesh, shifted, cam, GRID, surface_offset=sim.cfg.radius)
    assert out["obs"].shape == out["flow"].shape and len(out["goal"]) == len(out["obs"])
    np.testing.assert_allclose(
        out["flow"], np.tile([0.02, 0.0, 0.0], (len(out["obs"]), 1)), atol=1e-6
    )
    assert out["surface_mm"].max() < 2.0
    p = obs_mesh
    c = GRID - 1
    nan = np.full(3, np.nan)  # one arm
    sim.pick_and_place(np.array([p[0], nan]), np.array([p[0] + [0.08, 0.08, 0], nan]))
    goal_mesh = sim.positions().copy()
    out = camera_sample(
        depth, sim.render_depth(64), obs_mesh, goal_mesh, cam, GRID, surface_offset=sim.cfg.radius
    )
    near = np.linalg.norm(out["obs"][:, :2] - obs_mesh[0, :2], axis=1) < 0.02  # 8 mm pixels
    assert near.any()
    moved = out["obs"][near] + out["flow"][near]
    assert np.linalg.norm(moved[:, :2] - goal_mesh[0, :2], axis=1).max() < 0.02
    far = np.linalg.norm(out["obs"][:, :2] - obs_mesh[c * GRID + c, :2], axis=1) < 0.02
    assert np.abs(out["flow"][far]).max() < 0.01  # the opposite corner stays


def test_surface_samples_see_the_top_layer_only():
    """A half fold by hand (the x < 0 half laid over the x > 0 half, 4 mm up): the camera-like
    samples lie on the upper layer, and their flows carry each to its own material."""
    from ffan_jax.data.camera import surface_samples
    from ffan_jax.sim.folds import flat_cloth

    flat = flat_cloth(GRID)
    folded = flat.copy()
    left = folded[:, 0] < 0
    folded[left, 0] = -folded[left, 0]
    folded[left, 2] += 0.004
    pts, flow, mask = jax.jit(surface_samples, static_argnums=(3, 4))(
        jax.random.key(0), jnp.asarray(flat), jnp.asarray(folded), GRID, 200
    )
    pts, flow, mask = (np.asarray(x) for x in (pts, flow, mask))
    assert mask.all() and pts.shape == (200, 3)
    assert np.abs(pts[:, 2] - flat[0, 2]).max() < 1e-6  # the flat cloth: one layer
    # The folded state seen from above: only its upper (x < 0 material) layer.
    up, _, seen = (
        np.asarray(x)
        for x in surface_samples(
            jax.random.key(1), jnp.asarray(folded), jnp.asarray(folded), GRID, 200
        )
    )
    assert seen.all() and (up[:, 2] > flat[0, 2] + 0.002).mean() > 0.9
    # A flat point's flow takes it to where its material lies after the fold.
    moved = pts + flow
    was_left = pts[:, 0] < -0.02
    assert np.allclose(moved[was_left, 0], -pts[was_left, 0], atol=1e-5)


def test_flownet_learns_the_flow_of_camera_clouds():
    """A CPU-sized run on camera-like samples of procedural folds (no mesh given to the net):
    300 steps take the validation error well below predicting zero flow."""
    import optax

    from ffan_jax.models import create_model
    from ffan_jax.sim.folds import flat_cloth
    from ffan_jax.train.camera import (
        CameraSamples,
        camera_batch,
        camera_flow_error,
        make_camera_flownet_step,
    )

    cfg = CameraSamples(grid=10, n_obs=128, n_goal=128, k=6)
    flat = flat_cloth(10)
    gd, params = nnx.split(
        create_model("flownet", {"width": 32, "heads": 4, "edge_features": True})
    )
    tx = optax.adam(3e-3)
    opt = tx.init(params)
    step = make_camera_flownet_step(gd, tx, flat, cfg, 8)
    val = camera_batch(jax.random.split(jax.random.key(99), 32), jnp.asarray(flat), cfg)
    m = val["obs_mask"].astype(jnp.float32)
    zero = float(1000 * jnp.sum(jnp.linalg.norm(val["flow"], axis=-1) * m) / jnp.sum(m))
    for i in range(300):
        params, opt, metrics = step(params, opt, jax.random.key(i))
        assert np.isfinite(float(metrics["loss"]))
    err = float(camera_flow_error(nnx.merge(gd, params), val, cfg.k))
    assert err < 0.75 * zero, (err, zero)


def test_the_camera_policy_acts_on_clouds_of_their_own_sizes():
    """The paper's pipeline on clouds (untrained networks): one jitted call on a 40-point
    observation and a 55-point goal padded to other sizes; picks are real observed points,
    place = pick + flow, padded points get no flow; without the alignment the action does not
    depend on the goal's point order; the rotation search runs on a subsample of each cloud;
    mesh-only settings are refused."""
    from ffan_jax.align.ransac import RansacConfig
    from ffan_jax.models import create_model
    from ffan_jax.policy import PolicyConfig
    from ffan_jax.policy.camera import make_camera_policy

    rng = np.random.default_rng(3)
    fl = create_model("flownet", {"width": 32, "heads": 4, "edge_features": True}, seed=0)
    p1 = create_model("picknet1", {"width": 16, "heads": 2}, seed=1)
    p2 = create_model("picknet2", {"width": 16, "heads": 2}, seed=2)
    fgd, fp = nnx.split(fl)
    pgd, pp = nnx.split(nnx.Dict({"picknet1": p1, "picknet2": p2}))
    params = {"flownet": fp, "picknet": pp}
    obs_pts = rng.uniform(-0.1, 0.1, (40, 3)).astype(np.float32) * [1, 1, 0.05]
    goal_pts = rng.uniform(-0.1, 0.1, (55, 3)).astype(np.float32) * [1, 1, 0.05]
    o, om = pad_cloud(obs_pts, 48)
    g, gm = pad_cloud(goal_pts, 64)
    search = PolicyConfig(
        ransac=RansacConfig(hypotheses=64, in_plane=True),
        first_pass="search",
        search_angles=4,
        search_hypotheses=32,
        search_score="shape-chamfer",
        search_refine=1,
        keep_identity=True,
        shape_rounds=1,
    )
    for cfg, points in (
        (PolicyConfig(ransac=RansacConfig(hypotheses=64, in_plane=True)), None),
        (search, 24),  # the search on 24 points of each cloud
        (PolicyConfig(align=False), None),
    ):
        gds = {"flownet": fgd, "picknet": pgd}
        turns = 1 if points is None else 2  # the search's fit also tried turned
        policy = jax.jit(make_camera_policy(gds, cfg, k=6, search_points=points, fit_turns=turns))
        if points is not None:  # the search on an alignment FlowNet of its own
            al = create_model("flownet", {"width": 32, "heads": 4, "edge_features": True}, seed=5)
            agd, ap = nnx.split(al)
            two = make_camera_policy({**gds, "align_flownet": agd}, cfg, k=6, search_points=points)
            other = jax.jit(two)({**params, "align_flownet": ap}, o, om, g, gm, jax.random.key(0))
            assert np.isfinite(np.asarray(other.flow)).all()
        act = policy(params, o, om, g, gm, jax.random.key(0))
        verts = np.asarray(act.pick_vertex)
        arms = np.asarray(act.arms)
        assert ((verts < 40) | (verts == -1)).all()
        flow = np.asarray(act.flow)
        assert np.isfinite(flow).all() and (flow[40:] == 0).all()
        for a in range(2):
            if arms[a]:
                np.testing.assert_allclose(act.pick[a], o[verts[a]], atol=1e-6)
                np.testing.assert_allclose(act.place[a], o[verts[a]] + flow[verts[a]], atol=1e-6)
    perm = rng.permutation(55)
    g2, gm2 = pad_cloud(goal_pts[perm], 64)
    again = policy(params, o, om, g2, gm2, jax.random.key(0))  # align=False
    assert np.abs(np.asarray(again.flow) - flow).max() <= 1e-5
    with pytest.raises(ValueError, match="the camera policy has no"):
        make_camera_policy({"flownet": fgd, "picknet": pgd}, PolicyConfig(turns=2))
    with pytest.raises(ValueError, match="the camera policy has no"):
        make_camera_policy(gds, PolicyConfig(shape_rounds=1, shape_static=0.01))
    with pytest.raises(ValueError, match="scores by 'inliers' or 'shape-chamfer'"):
        make_camera_policy(gds, PolicyConfig(first_pass="search", search_score="chamfer"))
    with pytest.raises(ValueError, match="search_points must exceed k"):
        make_camera_policy(gds, search, k=6, search_points=6)
    with pytest.raises(ValueError, match="fit_turns must be >= 1"):
        make_camera_policy(gds, search, k=6, fit_turns=0)
    with pytest.raises(ValueError, match=r"pick_reach must be in \[0, 2\]"):
        make_camera_policy(gds, search, k=6, pick_reach=-0.5)
    reach = jax.jit(make_camera_policy(gds, PolicyConfig(align=False), k=6, pick_reach=0.5))
    act = reach(params, o, om, g, gm, jax.random.key(0))
    assert np.isfinite(np.asarray(act.pick)[np.asarray(act.arms)]).all()
    for bad in (-1, 1, 2, 16.5, True):
        with pytest.raises(ValueError, match="place_fit must be 0"):
            make_camera_policy(gds, search, k=6, place_fit=bad)
    fitted = jax.jit(make_camera_policy(gds, PolicyConfig(align=False), k=6, place_fit=12))
    act = fitted(params, o, om, g, gm, jax.random.key(0))
    for a in np.flatnonzero(np.asarray(act.arms)):
        assert np.isfinite(np.asarray(act.place[a])).all()
        assert np.linalg.norm(np.asarray(act.place[a]) - np.asarray(act.pick[a])) < 1.0


def test_graph_and_camera_policy_refuse_bad_clouds():
    from ffan_jax.models import create_model
    from ffan_jax.policy.camera import make_camera_policy

    pts, mask = pad_cloud(np.random.default_rng(4).uniform(size=(10, 3)), 12)
    with pytest.raises(ValueError, match="k must be in"):
        neighbour_edges(jnp.asarray(pts), jnp.asarray(mask), 12)
    with pytest.raises(ValueError, match="points must be \\(N, 3\\)"):
        neighbour_edges(jnp.asarray(pts[:, :2]), jnp.asarray(mask), 3)
    fgd, fp = nnx.split(create_model("flownet", {"width": 16, "heads": 2}))
    pn = {
        k: create_model(k, {"width": 16, "heads": 2}, seed=i)
        for i, k in enumerate(("picknet1", "picknet2"))
    }
    pgd, pp = nnx.split(nnx.Dict(pn))
    policy = make_camera_policy({"flownet": fgd, "picknet": pgd}, k=3)
    params, key = {"flownet": fp, "picknet": pp}, jax.random.key(0)
    bad = pts.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="obs contains NaN"):
        policy(params, bad, mask, pts, mask, key)
    with pytest.raises(ValueError, match="masks must be"):
        policy(params, pts, mask[:5], pts, mask, key)


def test_pixel_samples_match_the_top_cameras_cloud(sim):
    """`pixel_samples`, the camera stage's sampler: on the flat cloth as many points as the
    rendered depth image has cloth pixels (within 5%), spaced a pixel apart, each on the mesh
    with its exact flow; a hand half fold is seen as its upper layer, about half as many."""
    from ffan_jax.data.camera import pixel_samples, surface_flow
    from ffan_jax.sim.folds import flat_cloth

    cloud_cfg = CloudConfig(max_points=5000)
    cam = sim.camera(cloud_cfg.image_size)
    pixel = cam.world_from_cam[2, 3] / cam.K[0, 0]  # the pixel's footprint on the table
    flat = flat_cloth(GRID)
    sim.reset(flat)
    rendered = observe(sim, cloud_cfg)
    fn = jax.jit(lambda k, m, g: pixel_samples(k, m, g, GRID, 2000, pixel=pixel))
    pts, flow, mask = (np.asarray(x) for x in fn(jax.random.key(0), flat, flat))
    seen = pts[mask]
    assert abs(len(seen) - len(rendered)) <= 0.05 * len(rendered), (len(seen), len(rendered))
    nn = np.sort(np.linalg.norm(seen[:, None, :2] - seen[None, :, :2], axis=-1), axis=1)[:, 1]
    assert abs(np.median(nn) - pixel) < 0.1 * pixel
    assert np.abs(flow[mask]).max() < 1e-6 and (pts[~mask] == 0).all()
    folded = flat.copy()
    left = folded[:, 0] < 0
    folded[left, 0] = -folded[left, 0]
    folded[left, 2] += 0.004
    pts, flow, mask = (np.asarray(x) for x in fn(jax.random.key(1), flat, folded))
    label, dist = surface_flow(pts[mask], flat, folded, GRID)
    assert dist.max() < 1e-6 and np.abs(label - flow[mask]).max() < 1e-5
    top, _, tmask = (np.asarray(x) for x in fn(jax.random.key(2), folded, folded))
    assert 0.4 < tmask.sum() / mask.sum() < 0.65
    assert (top[tmask, 2] > flat[0, 2] + 0.002).mean() > 0.95  # the upper layer


def test_pixel_samples_keep_by_farthest_points_as_the_camera_path_does(sim):
    """keep="fps": n of the seen pixels by farthest-point sampling, as `observe` keeps its
    points: the kept cloud spans the whole seen cloud (its extremes, where corner picks are),
    and `farthest_masked` gives `farthest_points`' indices on a real cloud; bad keeps are
    refused."""
    from ffan_jax.data.camera import pixel_samples
    from ffan_jax.sim.folds import flat_cloth
    from ffan_jax.sim.observe import farthest_masked

    flat = jnp.asarray(flat_cloth(GRID))
    pixel = 0.01
    everything = pixel_samples(jax.random.key(1), flat, flat, GRID, 4000, pixel=pixel)
    all_pts = np.asarray(everything[0])[np.asarray(everything[2])]
    assert len(all_pts) > 300
    span = np.ptp(all_pts[:, :2], 0)
    for keep, slack in (("fps", 1e-6), ("random", None)):
        pts, _, mask = (
            np.asarray(x)
            for x in pixel_samples(jax.random.key(1), flat, flat, GRID, 100, pixel=pixel, keep=keep)
        )
        kept = pts[mask]
        assert len(kept) == 100 and all(any((p == all_pts).all(1)) for p in kept)
        if slack is not None:  # the corners' pixels are kept
            assert (np.ptp(kept[:, :2], 0) >= span - slack).all()
    m = len(all_pts) - 7
    idx = np.asarray(farthest_masked(jnp.asarray(all_pts), jnp.arange(len(all_pts)) < m, 50))
    np.testing.assert_array_equal(idx, farthest_points(all_pts[:m], 50))
    with pytest.raises(ValueError, match="keep must be one of"):
        pixel_samples(jax.random.key(1), flat, flat, GRID, 100, pixel=pixel, keep="grid")
    # The camera a FlowNet of finer pixels was trained for: 128 px for 4.2 mm.
    from ffan_jax.sim.observe import cloud_for_pixel

    assert cloud_for_pixel(0.0084).image_size == 64 and cloud_for_pixel(0.0042).image_size == 128
    assert sim.camera(64).pixel_size_at_table == pytest.approx(0.0084, rel=0.01)
    with pytest.raises(ValueError, match="pixel must be > 0"):
        cloud_for_pixel(0.0)


def test_masked_search_ignores_the_padding():
    """`search_candidates` on padded clouds with their masks gives the unpadded clouds' placements,
    fits and scores (an exact flow to each candidate); without the masks the padding moves
    the placements. The masked Chamfer distance is the real points'."""
    from ffan_jax.align.shape import chamfer_distance
    from ffan_jax.policy import PolicyConfig, search_candidates

    rng = np.random.default_rng(5)
    obs = rng.uniform(-0.1, 0.1, (30, 3)).astype(np.float32) * [1, 1, 0.05]
    goal = obs @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32).T + [0.02, 0, 0]
    cfg = PolicyConfig(
        first_pass="search",
        search_angles=8,
        search_place="edges",
        search_score="shape-chamfer",
        search_hypotheses=32,
        iterations=1,
    )

    def exact(o, c):  # index-matched: the candidate's own point of each observed point
        return c - o

    base = search_candidates(exact, jnp.asarray(obs), jnp.asarray(goal), jax.random.key(0), cfg)
    po, om = pad_cloud(obs, 40)
    pg, gm = pad_cloud(goal, 40)
    po[30:], pg[30:] = 0.5, -0.5  # padding far off: it would move every box and centroid
    masked = search_candidates(
        exact, jnp.asarray(po), jnp.asarray(pg), jax.random.key(0), cfg, None, om, gm
    )
    np.testing.assert_allclose(masked.cands[:, :30], base.cands, atol=1e-6)
    np.testing.assert_allclose(masked.fits.rotation, base.fits.rotation, atol=1e-5)
    assert np.abs(np.asarray(base.score)).max() < 2e-5  # exact flows: every shape matches

    def half(o, c):  # halfway to each candidate: shapes that differ, scored on real points
        return 0.5 * (c - o)

    args = (jnp.asarray(po), jnp.asarray(pg), jax.random.key(0), cfg, None, om, gm)
    base = search_candidates(half, jnp.asarray(obs), jnp.asarray(goal), jax.random.key(0), cfg)
    # (to chamfer_distance's float32 precision, about 0.01 mm)
    np.testing.assert_allclose(search_candidates(half, *args).score, base.score, atol=1e-5)
    assert np.ptp(np.asarray(base.score)) > 0.005
    plain = search_candidates(exact, jnp.asarray(po), jnp.asarray(pg), jax.random.key(0), cfg)
    assert np.abs(np.asarray(plain.cands[:, :30]) - np.asarray(base.cands)).max() > 0.05
    x, y = rng.normal(size=(20, 3)), rng.normal(size=(25, 3))
    xp, xm = pad_cloud(x, 32)
    yp, ym = pad_cloud(y, 30)
    np.testing.assert_allclose(
        chamfer_distance(xp, yp, xm, ym), chamfer_distance(x, y), rtol=1e-5, atol=1e-6
    )


def test_rotation_search_fits_only_the_chosen_candidate_as_all_would():
    """With `search_batch` 1, a shape score and `search_top` 1 `rotation_search` takes the
    candidates one by one and fits RANSAC to the chosen one alone: its fit is the one
    `search_candidates` (all candidates at once, `search_batch` 0) fits to every candidate and
    then picks (the same key), with and without padding masks; with "inliers" it fits all."""
    from ffan_jax.policy import PolicyConfig, rotation_search, search_candidates

    rng = np.random.default_rng(6)
    obs = rng.uniform(-0.1, 0.1, (30, 3)).astype(np.float32) * [1, 1, 0.05]
    goal = obs @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32).T + [0.02, 0, 0]

    def partway(o, c):  # most of the way to each candidate, with a twist: shapes that differ,
        # and correspondences noisy enough that RANSAC's fit depends on its key
        return 0.8 * (c - o) + 0.03 * jnp.sin(40.0 * o[:, ::-1])

    po, om = pad_cloud(obs, 40)
    pg, gm = pad_cloud(goal, 40)
    po[30:], pg[30:] = 0.5, -0.5
    for score in ("shape-chamfer", "inliers"):
        cfg = PolicyConfig(
            first_pass="search",
            search_angles=8,
            search_place="edges",
            search_score=score,
            search_hypotheses=4,
            search_refine=0,
            iterations=1,
        )
        one_by_one = dataclasses.replace(cfg, search_batch=1)
        for args in ((obs, goal, None, None), (po, pg, om, gm)):
            o, g, m_o, m_g = (None if a is None else jnp.asarray(a) for a in args)
            key = jax.random.key(3)
            found = search_candidates(partway, o, g, key, cfg, None, m_o, m_g)
            best = int(jnp.argmax(found.score))
            res = rotation_search(partway, o, g, key, one_by_one, None, m_o, m_g)
            np.testing.assert_allclose(res.rotation, found.fits.rotation[best], atol=1e-6)
            np.testing.assert_allclose(res.translation, found.fits.translation[best], atol=1e-6)
            assert int(res.score) == int(found.fits.score[best])
    with pytest.raises(ValueError, match="search_batch"):
        PolicyConfig(search_batch=-1)


def test_camera_stages_train_validate_and_resume(tiny_data, tmp_path):
    """The camera stages on the tests' 10 x 10 cloth. `camera_flownet` starts from a trained
    `flownet`, draws camera clouds of procedural folds in the step, validates on the dataset's
    pairs seen as camera clouds next to zero flow, and a stopped run resumes to the same
    parameters; `camera_align_flownet` goes on from it on turned goals; `camera_picknet` trains
    on the dataset's samples seen as clouds; `camera_final_flownet` adds a refinement to it, and
    the camera policy's loader takes it for the second pass. Unsupported settings are
    refused."""
    from ffan_jax.checkpoints import load_trained
    from ffan_jax.config import load_config
    from ffan_jax.train.trainer import train_stage

    cfg = load_config("test")
    cfg["data"]["dir"] = tiny_data
    cfg["flownet"]["steps"] = 5
    cfg["camera_flownet"] = {
        **{k: cfg["flownet"][k] for k in ("model", "lr", "warmup_steps", "log_every")},
        "init": "flownet",
        "batch_size": 4,
        "steps": 12,
        "camera": {"n_obs": 96, "n_goal": 96, "k": 6, "sampler": "pixels", "pixel": 0.03},
        "procedural": {"fraction": 1.0, "pretrain_steps": 0, "generator": {}},
        "eval_every": 6,
        "ckpt_every": 6,
    }
    run = tmp_path / "run"
    train_stage(cfg, str(run / "flownet"), "flownet", progress=False)
    kw = {"init_dir": str(run / "flownet"), "progress": False}
    val = train_stage(cfg, str(run / "camera_flownet"), "camera_flownet", **kw)
    assert 0 < val["flow_error_mm"] and 0 < val["zero_flow_mm"] and np.isfinite(val["loss"])
    part = tmp_path / "part" / "camera_flownet"
    train_stage(cfg, str(part), "camera_flownet", stop_after=6, **kw)
    train_stage(cfg, str(part), "camera_flownet", resume=True, **kw)
    a, b = (load_trained(str(d), "camera_flownet")[0] for d in (run / "camera_flownet", part))
    for x, y in zip(
        jax.tree.leaves(nnx.state(a, nnx.Param)),
        jax.tree.leaves(nnx.state(b, nnx.Param)),
        strict=True,
    ):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The alignment's camera FlowNet: from camera_flownet, on goals turned and moved, on clouds
    # thinned to 24 points or more (validated at full density and on 24 points).
    cfg["camera_align_flownet"] = {
        **cfg["camera_flownet"],
        "init": "camera_flownet",
        "steps": 4,
        "camera": {**cfg["camera_flownet"]["camera"], "min_points": 24},
        "augment": {"rotate": True, "max_angle_deg": 10.0, "max_translation": 0.05},
    }
    kw_a = {"init_dir": str(run / "camera_flownet"), "progress": False}
    cfg["camera_align_flownet"]["flow_weight"] = 4.0  # the weighted loss trains as well
    val = train_stage(cfg, str(run / "camera_align_flownet"), "camera_align_flownet", **kw_a)
    assert np.isfinite(val["flow_error_mm"]) and np.isfinite(val["flow_error_24_points_mm"])
    assert val["zero_flow_24_points_mm"] > 0 and val["top_zero_flow_mm"] > val["zero_flow_mm"]
    assert np.isfinite(val["top_flow_error_mm"])
    # Both PickNets on the dataset's samples seen as clouds, on camera_flownet's flow.
    cfg["camera_picknet"] = {
        "model": {"width": 16, "heads": 2},
        "batch_size": 4,
        "lr": 3e-3,
        "warmup_steps": 2,
        "steps": 6,
        "flow_input": "predicted",
        "label_sigma": 0.02,
        "gaussian_sigma": 0.03,
        "pick_weight": 10.0,
        "camera": dict(cfg["camera_flownet"]["camera"]),
        "eval_every": 6,
        "ckpt_every": 6,
        "log_every": 3,
    }
    pv = train_stage(
        cfg,
        str(run / "camera_picknet"),
        "camera_picknet",
        flownet_dir=str(run / "camera_flownet"),
        progress=False,
    )
    assert np.isfinite(pv["loss"]) and 0 <= pv["pick1_accuracy"] <= 1
    # The second pass's FlowNet: camera_flownet with a local refinement (init_partial), which
    # the camera policy's loader takes for the second pass when the directory has it.
    cfg["camera_final_flownet"] = {
        **cfg["camera_flownet"],
        "init": "camera_flownet",
        "init_partial": True,
        "steps": 4,
        "model": {**cfg["camera_flownet"]["model"], "refine_neighbours": 4},
    }
    val = train_stage(cfg, str(run / "camera_final_flownet"), "camera_final_flownet", **kw_a)
    assert np.isfinite(val["flow_error_mm"])
    from ffan_jax.checkpoints import load_policy

    _, params, info = load_policy(str(run), "ffan-camera")
    assert info["final_flownet"] and info["align_flownet"]
    assert any(path[0] == "refine" for path in dict(nnx.to_flat_state(params["final_flownet"])))
    assert not any(path[0] == "refine" for path in dict(nnx.to_flat_state(params["flownet"])))
    cfg["camera_picknet"]["scene_maps"] = "mesh"
    with pytest.raises(ValueError, match="camera_picknet.scene_maps is not supported"):
        train_stage(cfg, str(tmp_path / "badpick"), "camera_picknet", progress=False)
    cfg["camera_flownet"]["camera"]["sampler"] = "mesh"
    with pytest.raises(ValueError, match="camera sampler must be one of"):
        train_stage(cfg, str(tmp_path / "bad"), "camera_flownet", **kw)
    cfg["camera_flownet"]["camera"].update(sampler="pixels", min_points=200)
    with pytest.raises(ValueError, match="camera min_points must be 0 or in"):
        train_stage(cfg, str(tmp_path / "bad"), "camera_flownet", **kw)
    cfg["camera_flownet"]["camera"]["min_points"] = 0
    cfg["camera_flownet"]["flow_weight"] = -1.0
    with pytest.raises(ValueError, match="flow_weight must be a number >= 0"):
        train_stage(cfg, str(tmp_path / "bad"), "camera_flownet", **kw)
    assert not (tmp_path / "bad").exists()


def test_flow_weights_favour_the_points_that_move_most():
    """`flow_weights`: 1 + w x |flow| / the sample's largest over its real points (padding
    ignored), and `top_flow_error` reads the error at each sample's point of largest flow."""
    from ffan_jax.train.camera import flow_weights, top_flow_error

    flow = jnp.zeros((2, 4, 3)).at[0, 0, 0].set(0.2).at[0, 1, 1].set(0.1).at[1, 2, 2].set(0.05)
    flow = flow.at[1, 3, 0].set(9.0)  # a padded point's flow is ignored
    mask = jnp.array([[True, True, True, False], [True, True, True, False]])
    b = {"flow": flow, "obs_mask": mask}
    w = np.asarray(flow_weights(b, 4.0))
    np.testing.assert_allclose(w[0, :3], [5.0, 3.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(w[1, :3], [1.0, 1.0, 5.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(flow_weights(b, 0.0)), 1.0)
    e = jnp.array([[0.001, 0.002, 0.003, 0.0], [0.004, 0.005, 0.006, 0.0]])
    np.testing.assert_allclose(float(top_flow_error(e, b)), 1000.0 * (0.001 + 0.006) / 2, rtol=1e-5)
    one = jnp.array([0.0, 1.0])  # the second sample alone
    np.testing.assert_allclose(float(top_flow_error(e, b, one)), 6.0, rtol=1e-5)


def test_thinned_clouds_keep_a_random_subset_of_their_points():
    """`thin_mask` keeps only real points, between min_points and all of them (fewer real points:
    all of them), every count in that range reachable, and exactly n with min = max = n."""
    from ffan_jax.train.camera import thin_mask

    mask = jnp.arange(300) < 250
    kept = np.stack([np.asarray(thin_mask(jax.random.key(i), mask, 20)) for i in range(300)])
    counts = kept.sum(1)
    assert not kept[:, 250:].any() and counts.min() >= 20 and counts.max() <= 250
    assert (counts < 40).any() and (counts > 150).any()  # log-uniform over [20, 250]
    assert kept[:, :250].mean(0).max() < 2.5 * kept[:, :250].mean(0).min()  # none favoured
    exact = thin_mask(jax.random.key(0), mask, 30, 30)
    assert int(exact.sum()) == 30
    few = jnp.arange(300) < 12
    assert np.array_equal(np.asarray(thin_mask(jax.random.key(1), few, 20)), np.asarray(few))


def test_grasp_at_the_point_carries_the_vertex_at_its_offset():
    """`ClothConfig.grasp_at="point"`: a pick 6 mm off the corner (diagonally inward) moves the
    corner vertex by place - pick, not to the place point, so it lands about that offset away
    from where the default grasp ("vertex") lands it. The default stays out of the simulator's
    record, so existing datasets and their cache keys stand."""
    from ffan_jax.sim.cloth import simulator_record
    from ffan_jax.sim.folds import flat_cloth

    ends = {}
    for mode in ("vertex", "point"):
        s = ClothSim(ClothConfig(grid=25, grasp_at=mode))  # the 12 x 12 cloth slips here
        s.reset(flat_cloth(25))
        c = s.positions()[0].copy()
        pick = np.array([c + [0.006, 0.006, 0.0], [np.nan] * 3])
        place = np.array([c + [0.08, 0.08, 0.0], [np.nan] * 3])
        s.pick_and_place(pick, place)
        ends[mode] = s.positions()[0]
        assert np.linalg.norm(ends[mode][:2] - c[:2]) > 0.05  # the grasp held: it was carried
        s.close()
    shift = ends["vertex"][:2] - ends["point"][:2]
    np.testing.assert_allclose(shift, [0.006, 0.006], atol=0.0025)
    assert "grasp_at" not in simulator_record(ClothConfig(grid=GRID))
    assert simulator_record(ClothConfig(grid=GRID, grasp_at="point"))["grasp_at"] == "point"
    with pytest.raises(ValueError, match="grasp_at must be"):
        ClothConfig(grasp_at="nearest")


def test_shape_rounds_on_clouds_register_the_top_layer_of_padded_clouds():
    """The camera policy's shape rounds: `top_layer` keeps the real points no higher layer
    covers, and `shape_align_in_plane` over masked clouds finds a small turn whatever the
    padding holds; with a hidden layer left in, the centroids disagree and the fit is off."""
    from ffan_jax.align.shape import shape_align_in_plane, top_layer
    from ffan_jax.geometry import rotation_z

    xs = np.linspace(-0.1, 0.1, 21, dtype=np.float32)
    sheet = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    # An L-shaped sheet (not symmetric under small turns) and a flap folded onto its corner.
    sheet = sheet[(sheet[:, 0] < 0.0) | (sheet[:, 1] < 0.0)]
    base = np.concatenate([sheet, np.zeros((len(sheet), 1), np.float32)], 1)
    flap = base[(base[:, 0] < -0.05) & (base[:, 1] < -0.05)] + [0.0, 0.0, 0.004]
    pred = np.concatenate([base, flap])
    pts, mask = pad_cloud(pred, len(pred) + 20)
    pts[len(pred) :] = 0.3  # padding far off: it must count nowhere
    seen = np.asarray(top_layer(jnp.asarray(pts), jnp.asarray(mask), 0.006, 0.003))
    under = (base[:, 0] < -0.05) & (base[:, 1] < -0.05)
    assert not seen[len(pred) :].any() and seen[len(base) : len(pred)].all()  # padding; flap
    np.testing.assert_array_equal(seen[: len(base)], ~under)  # the sheet under the flap is hidden
    # The goal: the visible surface (sheet points once each), turned by 3 deg and moved.
    angle = np.deg2rad(3.0)
    rot = np.asarray(rotation_z(angle))
    goal = base @ rot.T + [0.01, -0.02, 0.0]
    g, gm = pad_cloud(goal, len(goal) + 7)
    g[len(goal) :] = -0.4
    r, t = shape_align_in_plane(
        jnp.asarray(pts), jnp.asarray(g), sigma=0.01, src_mask=jnp.asarray(seen), dst_mask=gm
    )
    got = float(np.arctan2(r[1, 0], r[0, 0]))
    assert abs(np.rad2deg(got - angle)) < 0.2
    moved = base @ np.asarray(r).T + np.asarray(t)
    assert np.abs(moved - goal).max() < 0.002
    # All real points (the hidden layer too): the flap pulls the centroid, the fit is worse.
    r2, t2 = shape_align_in_plane(
        jnp.asarray(pts), jnp.asarray(g), sigma=0.01, src_mask=jnp.asarray(mask), dst_mask=gm
    )
    assert np.abs(base @ np.asarray(r2).T + np.asarray(t2) - goal).max() > 0.004


def test_best_turned_fit_keeps_the_turn_that_explains_the_goal():
    """`best_turned_fit` tries the fit composed with turns of the observation about its
    centroid: on an L-shaped cloth (no quarter-turn symmetry) with a fit a quarter turn off,
    the turned fit that undoes it explains the goal exactly and is kept; with one turn the fit
    is returned unchanged."""
    from ffan_jax.geometry import rotation_z
    from ffan_jax.policy import PolicyConfig
    from ffan_jax.policy.camera import best_turned_fit

    xs = np.linspace(-0.1, 0.1, 11, dtype=np.float32)
    sheet = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    sheet = sheet[(sheet[:, 0] < 0.0) | (sheet[:, 1] < 0.0)] + [0.03, -0.02]
    pts = np.concatenate([sheet, np.zeros((len(sheet), 1), np.float32)], 1)
    o, om = pad_cloud(pts, len(pts) + 5)
    g, gm = pad_cloud(pts[::-1], len(pts) + 9)  # the goal is the cloth as it lies

    def still(obs, goal):  # a FlowNet that predicts no motion
        return jnp.zeros_like(obs)

    c = np.zeros(3, np.float32)
    c[:2] = pts[:, :2].mean(0)
    rot = np.asarray(rotation_z(np.pi / 2), np.float32)  # a quarter turn off
    trans = c - rot @ c
    cfg = PolicyConfig(iterations=1)
    r, t = best_turned_fit(still, jnp.asarray(o), om, jnp.asarray(g), gm, rot, trans, 4, cfg)
    np.testing.assert_allclose(np.asarray(r), np.eye(3), atol=1e-5)
    np.testing.assert_allclose(np.asarray(t), 0.0, atol=1e-6)
    r1, t1 = best_turned_fit(still, jnp.asarray(o), om, jnp.asarray(g), gm, rot, trans, 1, cfg)
    np.testing.assert_allclose(np.asarray(r1), rot, atol=1e-6)
    np.testing.assert_allclose(np.asarray(t1), trans, atol=1e-6)


def test_reach_out_moves_outline_picks_to_the_cloths_edge_with_the_flow_extrapolated():
    """A camera's points lie at its pixels' centres, inside the cloth's edge. `reach_out` at
    0.5 moves a corner point of a padded pixel lattice out by half a pixel along each side (to
    the corner of its pixel), a side point outwards and an inner point not at all; the flow
    there is the affine flow field's value, to 0.01 mm."""
    from ffan_jax.policy.camera import reach_out

    pixel = 0.0084
    xs = np.arange(10, dtype=np.float32) * pixel
    grid = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    pts = np.concatenate([grid, np.full((100, 1), 0.002, np.float32)], 1)
    o, om = pad_cloud(pts, 128)
    grad = np.array([[0.3, -0.8, 0.1], [0.5, 0.2, -0.05]], np.float32)
    flow = np.where(om[:, None], o[:, :2] @ grad + [0.01, -0.02, 0.0], 0.0).astype(np.float32)
    moves = {}
    for i in (0, 5, 55, 99):  # a corner, a side, an inner point, the opposite corner
        p, f = reach_out(jnp.asarray(o[i]), jnp.asarray(o), jnp.asarray(om), jnp.asarray(flow), 0.5)
        p, f = np.asarray(p), np.asarray(f)
        moves[i] = p - o[i]
        np.testing.assert_allclose(f, p[:2] @ grad + [0.01, -0.02, 0.0], atol=1e-5)
    np.testing.assert_allclose(moves[0], [-pixel / 2, -pixel / 2, 0.0], atol=1e-6)
    np.testing.assert_allclose(moves[99], [pixel / 2, pixel / 2, 0.0], atol=1e-6)
    assert abs(moves[5][0]) < 1e-6 and -pixel / 2 <= moves[5][1] < -pixel / 8
    np.testing.assert_allclose(moves[55], 0.0, atol=1e-6)


def test_rigid_place_follows_a_flaps_rigid_motion_and_ignores_padding():
    """Over a flap folded about the line x = 0.05 (a half turn about it, 4 mm up) the flow is
    rigid: `rigid_place` takes a pick to the motion's image of it, to 1e-5 m, also a pick
    outside its neighbours (the cloth's corner). With the flow 10% short at the picked point
    only, the fit's other points outvote it: the place misses by under a quarter of that.
    Padded points with garbage flow weigh nothing, and a cloud with fewer real points, or fewer
    rows, than asked still fits."""
    from ffan_jax.policy.camera import rigid_place

    xs = np.arange(8, dtype=np.float32) * 0.01 + 0.06
    pts = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], 1)  # (64, 3), x > 0.05
    rot = np.diag([-1.0, 1.0, -1.0]).astype(np.float32)  # a half turn about the y axis
    line = np.array([0.05, 0.0, 0.002], np.float32)

    def motion(p):
        return (p - line) @ rot.T + line

    o, om = pad_cloud(pts, 80)
    flow = np.where(om[:, None], motion(o) - o, 0.0).astype(np.float32)
    flow[~om] = 5.0  # garbage on the padded rows
    j = 63  # the lattice's far corner
    shrunk = flow.copy()
    shrunk[j] *= 0.9
    corner = pts[j] + np.array([0.004, 0.004, 0.0], np.float32)  # beyond the cloud
    for pick in (pts[j], corner):
        got = rigid_place(*map(jnp.asarray, (pick, o, om, flow)), 16)
        np.testing.assert_allclose(np.asarray(got), motion(pick), atol=1e-5)
    got = np.asarray(rigid_place(*map(jnp.asarray, (pts[j], o, om, shrunk)), 16))
    miss = np.linalg.norm(got - motion(pts[j]))
    assert miss < 0.25 * np.linalg.norm(0.1 * flow[j])  # its own flow alone misses by 10%
    few = rigid_place(*map(jnp.asarray, (pts[0], o, om, flow)), 72)  # 64 real of 72 asked
    np.testing.assert_allclose(np.asarray(few), motion(pts[0]), atol=1e-5)
    more = rigid_place(*map(jnp.asarray, (pts[0], o, om, flow)), 200)  # more than the 80 rows
    np.testing.assert_allclose(np.asarray(more), motion(pts[0]), atol=1e-5)
    off = np.asarray(rigid_place(*map(jnp.asarray, (pts[j], o, om, shrunk)), 3))
    assert np.isfinite(off).all()


def test_the_camera_policys_second_pass_may_have_a_flownet_of_its_own():
    """With graphdefs["final_flownet"] the second pass (the flow the picks and places come
    from) is that FlowNet's: without the alignment the action's flow is its flow to the goal,
    not the main FlowNet's, and with the alignment the fit is the same as without it (the
    alignment still reads the main FlowNet)."""
    from ffan_jax.align.ransac import RansacConfig
    from ffan_jax.models import create_model
    from ffan_jax.models.graphs import batch_neighbour_graph
    from ffan_jax.policy import PolicyConfig
    from ffan_jax.policy.camera import make_camera_policy

    rng = np.random.default_rng(4)
    model_cfg = {"width": 32, "heads": 4, "edge_features": True}
    fgd, fp = nnx.split(create_model("flownet", model_cfg, seed=0))
    final = create_model("flownet", {**model_cfg, "refine_neighbours": 4}, seed=9)
    ngd, npar = nnx.split(final)
    npar = jax.tree.map(
        lambda x: x + 0.1 * jnp.asarray(rng.standard_normal(x.shape), x.dtype), npar
    )
    p1 = create_model("picknet1", {"width": 16, "heads": 2}, seed=1)
    p2 = create_model("picknet2", {"width": 16, "heads": 2}, seed=2)
    pgd, pp = nnx.split(nnx.Dict({"picknet1": p1, "picknet2": p2}))
    params = {"flownet": fp, "picknet": pp, "final_flownet": npar}
    o, om = pad_cloud(rng.uniform(-0.1, 0.1, (40, 3)).astype(np.float32) * [1, 1, 0.05], 48)
    g, gm = pad_cloud(rng.uniform(-0.1, 0.1, (55, 3)).astype(np.float32) * [1, 1, 0.05], 64)
    gds = {"flownet": fgd, "picknet": pgd}
    key = jax.random.key(0)
    plain = make_camera_policy(
        {**gds, "final_flownet": ngd},
        PolicyConfig(align=False, iterations=1, flow_average="none"),
        k=6,
    )
    act = jax.jit(plain)(params, o, om, g, gm, key)
    model = nnx.merge(ngd, npar)
    mf, gf = om[None].astype(np.float32), gm[None].astype(np.float32)
    go = batch_neighbour_graph(jnp.asarray(o[None]), jnp.asarray(om[None]), 6)
    gg = batch_neighbour_graph(jnp.asarray(g[None]), jnp.asarray(gm[None]), 6)
    want = np.asarray(model(go, o[None], g[None], mf, gg, gf))[0]
    np.testing.assert_allclose(np.asarray(act.flow), np.where(om[:, None], want, 0.0), atol=1e-5)
    main_only = jax.jit(
        make_camera_policy(gds, PolicyConfig(align=False, iterations=1, flow_average="none"), k=6)
    )
    other = main_only({"flownet": fp, "picknet": pp}, o, om, g, gm, key)
    assert np.abs(np.asarray(other.flow) - np.asarray(act.flow)).max() > 1e-4
    cfg = PolicyConfig(ransac=RansacConfig(hypotheses=64, in_plane=True))
    with_final = make_camera_policy({**gds, "final_flownet": ngd}, cfg, k=6)
    a1 = jax.jit(with_final)(params, o, om, g, gm, key)
    a0 = jax.jit(make_camera_policy(gds, cfg, k=6))(
        {"flownet": fp, "picknet": pp}, o, om, g, gm, key
    )
    np.testing.assert_allclose(np.asarray(a1.rotation), np.asarray(a0.rotation), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a1.translation), np.asarray(a0.translation), atol=1e-6)


def test_camera_clouds_turn_the_goals_lattice_with_goal_turn():
    """`CameraSamples.goal_turn`: the goal cloud is seen on a pixel lattice turned by a random
    angle about the goal's centroid (off the observation's lattice, as a goal the policy's fit
    turned back is), its points still on the goal's surface and as many; without it both
    lattices share the axes. The observation and its flow do not change."""
    from ffan_jax.sim.folds import flat_cloth
    from ffan_jax.train.camera import CameraSamples, camera_clouds

    flat = jnp.asarray(flat_cloth(GRID))[None]
    keys = jax.random.split(jax.random.key(6), 1)

    def lattice_angle(pts):  # the pixel lattice's orientation mod 90 deg, from nearest pairs
        d = pts[:, None, :2] - pts[None, :, :2]
        n2 = np.sum(d**2, -1) + np.eye(len(pts)) * 1e9
        j = np.argmin(n2, 1)
        v = pts[j, :2] - pts[:, :2]
        return np.median(np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 90.0)

    base = dict(grid=GRID, n_obs=600, n_goal=600, sampler="pixels", pixel=0.01)
    plain = camera_clouds(keys, flat, flat, CameraSamples(**base))
    turned = camera_clouds(keys, flat, flat, CameraSamples(**base, goal_turn=True))
    np.testing.assert_array_equal(plain["obs"], turned["obs"])
    np.testing.assert_array_equal(plain["flow"], turned["flow"])
    g0 = np.asarray(plain["goal"][0])[np.asarray(plain["goal_mask"][0])]
    g1 = np.asarray(turned["goal"][0])[np.asarray(turned["goal_mask"][0])]
    a0, a1 = lattice_angle(g0), lattice_angle(g1)
    assert min(a0, 90.0 - a0) < 1.0  # on the axes
    assert 20.0 < a1 < 70.0, a1  # turned (this key's angle, 48.5 deg, is off a quarter turn)
    assert np.abs(g1[:, 2] - float(flat[0, 0, 2])).max() < 1e-6  # on the flat cloth
    half = 0.5 * np.ptp(np.asarray(flat[0, :, 0]))
    assert np.abs(g1[:, :2] - np.asarray(flat[0, :, :2]).mean(0)).max() <= half + 1e-6
    assert abs(len(g1) - len(g0)) <= 0.1 * len(g0)
    with pytest.raises(ValueError, match="goal_turn must be true or false"):
        CameraSamples(**base, goal_turn="yes")
