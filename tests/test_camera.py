"""Camera input (issue 17, its foundations): a depth image to the cloth's cloud, graphs over
clouds with no mesh, and training labels carried on the mesh's surface."""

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


def test_flow_for_a_camera_goal_ignores_its_point_order_and_size():
    """FlowNet with the goal on its own graph: relabelling the goal's points by a random
    permutation changes the observation's flow by at most 1e-5 m, and observation and goal
    of different sizes run in one jitted function."""
    from ffan_jax.models import create_model
    from ffan_jax.models.graphs import batch_neighbour_graph

    rng = np.random.default_rng(2)
    net = create_model("flownet", {"width": 32, "heads": 4, "edge_features": True}, seed=0)
    gd, params = nnx.split(net)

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
    depend on the goal's point order; mesh-only settings are refused."""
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
    for cfg in (
        PolicyConfig(ransac=RansacConfig(hypotheses=64, in_plane=True)),
        PolicyConfig(align=False),
    ):
        policy = jax.jit(make_camera_policy({"flownet": fgd, "picknet": pgd}, cfg, k=6))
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
