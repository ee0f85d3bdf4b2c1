"""The FabricFlowNet baseline: rendering, models, losses, training and closed-loop evaluation."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ffan_jax.baselines.ffn.models import cell_centres
from ffan_jax.baselines.ffn.raster import (
    ImageCamera,
    cloth_spacing,
    deproject,
    grid_triangles,
    project,
    rasterize,
)
from ffan_jax.baselines.ffn.train import ffn_images, masked_epe, pick_cells
from ffan_jax.models import create_model
from ffan_jax.sim import ClothConfig, ClothSim
from ffan_jax.train.losses import pick_loss_permutation_min


@pytest.fixture(scope="module")
def folded10():
    """A 10 x 10 cloth after one corner fold, and its MuJoCo depth images at 64 px."""
    sim = ClothSim(ClothConfig(grid=10))
    sim.reset()
    p = sim.positions()
    sim.pick_and_place(
        np.array([p[0], p[9]]), np.array([p[0] + [0.08, 0.1, 0], p[9] + [-0.08, 0.1, 0]])
    )
    out = sim.positions(), sim.render_depth(64), sim.triangles, sim.cfg.spacing
    sim.close()
    return out


def test_grid_triangles_match_simulator_mesh(folded10):
    _, _, tri, _ = folded10
    ours = {tuple(sorted(t)) for t in grid_triangles(10).tolist()}
    assert ours == {tuple(sorted(t)) for t in tri.tolist()}


def test_raster_matches_mujoco_depth_camera(folded10):
    pos, mj, _, spacing = folded10
    img, _ = rasterize(
        ImageCamera(64), jnp.asarray(pos, jnp.float32), grid_triangles(10), spacing=spacing
    )
    img = np.asarray(img)
    a, b = mj > 0, img > 0
    iou = (a & b).sum() / (a | b).sum()
    assert iou > 0.93, iou
    both = a & b
    assert np.median(np.abs(mj[both] - img[both])) < 5e-4  # metres


def test_projection_round_trip_and_numpy_camera():
    from ffan_jax.sim.cloth import Camera

    cam = ImageCamera(64)
    pts = jax.random.uniform(jax.random.key(0), (50, 3), minval=-0.2, maxval=0.2) * jnp.array(
        [1, 1, 0.1]
    )
    uv, depth = project(cam, pts)
    np.testing.assert_allclose(deproject(cam, uv, depth), pts, atol=1e-6)
    ref_uv, ref_d = Camera.top_down(cam.height, cam.fovy_deg, 64).project(np.asarray(pts))
    np.testing.assert_allclose(uv, ref_uv, atol=1e-4)
    np.testing.assert_allclose(depth, ref_d, atol=1e-6)
    assert cam.pixel_size == pytest.approx(Camera.top_down(0.65, 45.0, 64).pixel_size_at_table)


def test_ground_truth_flow_of_a_translation(folded10):
    pos, _, _, spacing = folded10
    cam = ImageCamera(64)
    obs = jnp.asarray(pos, jnp.float32)
    shift = jnp.array([0.05, -0.03, 0.0])
    d_obs, d_goal, flow = ffn_images(cam, 10, spacing, obs, obs + shift)
    m = np.asarray(d_obs) > 0
    assert m.sum() > 50 and (np.asarray(d_goal) > 0).sum() > 50
    want = np.array([0.05, 0.03]) / cam.pixel_size  # +x is +u; +y is -v (rows grow down)
    got = np.asarray(flow)[m]
    np.testing.assert_allclose(np.median(got, 0), want, rtol=0.03)
    assert np.all(np.asarray(flow)[~m] == 0)


def test_ffn_model_shapes_and_factory_errors():
    fl = create_model("ffn_flownet", {"image_size": 32})
    x = jnp.zeros((3, 32, 32))
    assert fl(x, x, 0.65).shape == (3, 32, 32, 2)
    with pytest.raises(ValueError, match="divisible by 32"):
        fl(jnp.zeros((1, 48, 48)), jnp.zeros((1, 48, 48)), 0.65)
    p1 = create_model("ffn_picknet1", {"image_size": 32, "width": 8})
    p2 = create_model("ffn_picknet2", {"image_size": 32, "width": 8})
    assert p1.logits(jnp.zeros((2, 32, 32, 2))).shape == (2, 64)
    assert p2.logits(jnp.zeros((2, 32, 32, 3))).shape == (2, 64)
    with pytest.raises(ValueError, match="input channels"):
        p1.logits(jnp.zeros((2, 32, 32, 3)))
    with pytest.raises(ValueError, match="unknown model config"):
        create_model("ffn_flownet", {"image_size": 32, "heads": 4})
    with pytest.raises(ValueError, match="multiple of 32"):
        create_model("ffn_flownet", {"image_size": 40})
    with pytest.raises(ValueError, match="unknown model"):
        create_model("ffn_other", {})


def test_masked_epe_counts_only_cloth_pixels():
    pred = jnp.zeros((1, 4, 4, 2))
    flow = jnp.zeros((1, 4, 4, 2)).at[0, 0, 0].set(jnp.array([3.0, 4.0]))
    depth = jnp.zeros((1, 4, 4)).at[0, 0, :2].set(0.6)
    assert float(masked_epe(pred, flow, depth, jnp.ones(1))) == pytest.approx(2.5)
    # An error off the cloth does not count.
    assert float(masked_epe(pred, flow.at[0, 3, 3].set(9.0), depth, jnp.ones(1))) == pytest.approx(
        2.5
    )


def test_permutation_min_pick_loss_on_cells():
    cells = cell_centres(32)  # (64, 3)
    key = jax.random.key(1)
    l1, l2a, l2b = jax.random.normal(key, (3, 2, 64))
    centres = jnp.broadcast_to(cells, (2, 64, 3))
    pv = jnp.array([[5, 40], [7, -1]])
    arms = jnp.array([[True, True], [True, False]])
    mask = jnp.ones(2)
    a = pick_loss_permutation_min(l1, l2a, l2b, centres, pv, arms, mask, 2.0, 1.0)
    # Swapping the arms (and the matching net-2 conditionings) leaves a bimanual loss unchanged.
    b = pick_loss_permutation_min(
        l1[:1], l2b[:1], l2a[:1], centres[:1], pv[:1, ::-1], arms[:1], mask[:1], 2.0, 1.0
    )
    a1 = pick_loss_permutation_min(
        l1[:1], l2a[:1], l2b[:1], centres[:1], pv[:1], arms[:1], mask[:1], 2.0, 1.0
    )
    assert float(a1) == pytest.approx(float(b), rel=1e-6)
    assert np.isfinite(float(a))


def test_pick_cells_locate_vertices():
    cam = ImageCamera(32)
    obs = (
        jnp.zeros((1, 4, 3))
        .at[0, 1]
        .set(jnp.array([0.0, 0.0, 0.0]))
        .at[0, 2]
        .set(jnp.array([0.1, 0.1, 0.0]))
    )
    cells = pick_cells(cam, obs, jnp.array([[1, -1]]))
    assert int(cells[0, 1]) == -1
    c = cell_centres(32)[int(cells[0, 0])]
    assert abs(float(c[0]) - 16) <= 2 and abs(float(c[1]) - 16) <= 2


def test_ffn_overfits_a_small_batch(tiny_data):
    """FFN's FlowNet fits a fixed batch of 4 to under half its starting error in 60 steps."""
    import optax

    from ffan_jax.baselines.ffn.train import make_ffn_flownet_fns
    from ffan_jax.data.loader import load_split
    from ffan_jax.train.batches import device_arrays

    ds = load_split(tiny_data, "train")
    batch = device_arrays(next(ds.batches(4, shuffle=False)))
    cfg = {
        "ffn_flownet": {
            "model": {"image_size": 32},
            "augment": {"max_angle_deg": 0.0, "max_translation": 0.0},
        }
    }
    model = create_model("ffn_flownet", {"image_size": 32})
    gd, params = nnx.split(model)
    tx = optax.adam(3e-3)
    opt = tx.init(params)
    step, evaluate = make_ffn_flownet_fns(gd, tx, cfg, 10, cloth_spacing(10))
    key = jax.random.key(0)
    first = float(evaluate(params, None, batch, key)["loss"])
    for i in range(60):
        params, opt, _ = step(params, opt, None, batch, jax.random.fold_in(key, i))
    last = float(evaluate(params, None, batch, key)["loss"])
    assert last < 0.5 * first, (first, last)


def test_ffn_end_to_end_evaluation(tiny_ffn_ckpt, tiny_goals):
    from ffan_jax.checkpoints import load_policy
    from ffan_jax.eval.closed_loop import evaluate

    res = evaluate("aligned", tiny_ffn_ckpt, "ffn", goals_dir=tiny_goals, workers=1, limit=1)
    row = res.rows[0]
    assert row["steps"] == 1
    assert np.isfinite(row["particle_mm"]) and np.isfinite(row["aligned_mm"])
    assert res.summary["method"] == "ffn"
    # Picks lie on the cloth: within the simulator's grasp radius of a vertex.
    policy, params, _ = load_policy(tiny_ffn_ckpt, "ffn")
    gs_start = np.load(os.path.join(tiny_goals, "aligned.npz"))["start"][0].astype(np.float32)
    goal = gs_start + np.array([0.05, 0.0, 0.0], np.float32)
    act = jax.jit(policy)(params, gs_start, goal, None, jax.random.key(0))
    for k in range(2):
        if act.arms[k]:
            d = np.linalg.norm(gs_start - np.asarray(act.pick[k]), axis=1).min()
            assert d < ClothConfig().grasp_radius
    # vmapped policy = per-scene calls
    batch = jax.vmap(policy, in_axes=(None, 0, 0, None, 0))(
        params,
        np.stack([gs_start, gs_start]),
        np.stack([goal, gs_start]),
        None,
        jax.random.split(jax.random.key(0), 2),
    )
    np.testing.assert_allclose(batch.flow[0], act.flow, atol=1e-4)


def test_ffn_missing_checkpoint_is_a_clear_error(tiny_ckpt, tiny_goals):
    from ffan_jax.eval.closed_loop import evaluate

    with pytest.raises(FileNotFoundError, match="no FFN checkpoint"):
        evaluate("aligned", tiny_ckpt, "ffn", goals_dir=tiny_goals, workers=1, limit=1)


def test_ffn_flownet_trains_on_procedural_folds_without_a_dataset(tmp_path):
    """ffn_flownet.procedural offers FFN the same procedural folds as FFAN, rasterised in the
    step: with fraction 1 no dataset is needed, and the targets are the folds' flows (with the
    placeholder's flat-to-flat pairs they would be zero)."""
    import json

    from ffan_jax.config import apply_overrides, load_config
    from ffan_jax.train.trainer import train_stage

    cfg = apply_overrides(load_config("test"), ["ffn_flownet.steps=10"])
    cfg["data"]["dir"] = str(tmp_path / "no-dataset")
    run = str(tmp_path / "run")
    with pytest.raises(FileNotFoundError):  # without procedural folds it needs the dataset
        train_stage(cfg, run, "ffn_flownet", progress=False)
    cfg["ffn_flownet"]["procedural"] = {"fraction": 1.0, "pretrain_steps": 0, "generator": {}}
    train_stage(cfg, str(tmp_path / "run2"), "ffn_flownet", progress=False)
    with open(os.path.join(tmp_path, "run2", "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f if '"train"' in line]
    assert rows and all(np.isfinite(r["loss"]) for r in rows)
    # Procedural targets: 27-34 mm here; the placeholder's zero targets gave 7-8 mm (the
    # untrained net's output alone).
    assert min(r["flow_error_mm"] for r in rows) > 15.0
