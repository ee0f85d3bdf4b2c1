"""The procedural fold generator (ffan_jax.data.procedural)."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ffan_jax.config import apply_overrides, load_config
from ffan_jax.data.procedural import (
    ProceduralConfig,
    noise_strain_bound,
    procedural_batch,
    procedural_config,
    procedural_pick_samples,
    procedural_samples,
)
from ffan_jax.eval.metrics import aligned_distance
from ffan_jax.sim.cloth import ClothConfig, ClothSim
from ffan_jax.train.trainer import train_stage

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

GRID = 25
SINGLE = ProceduralConfig(obs_folds=(1, 0, 0), goal_folds=(1, 0, 0), noise=0.0, crease_height=0.0)


@pytest.fixture(scope="module")
def cloth():
    sim = ClothSim(ClothConfig(grid=GRID))
    flat = np.asarray(sim.positions(), np.float32)
    edges = np.asarray(sim.edges, np.int64)
    sim.close()
    return flat, edges


def _batch(flat, cfg, b=64, seed=0):
    out = procedural_batch(jax.random.PRNGKey(seed), flat, batch_size=b, grid=GRID, cfg=cfg)
    return tuple(np.asarray(x) for x in out)


def _lengths(x, edges):
    return np.linalg.norm(x[..., edges[:, 0], :] - x[..., edges[:, 1], :], axis=-1)


def test_flow_is_goal_minus_obs_exactly(cloth):
    flat, _ = cloth
    for cfg in (ProceduralConfig(), ProceduralConfig(rotate_fraction=0.5, pair_angle_deg=30.0)):
        obs, goal, flow = _batch(flat, cfg)
        assert np.array_equal(flow, goal - obs)
        assert np.isfinite(goal).all() and np.abs(flow).max() > 0.01


def test_single_folds_keep_edge_lengths(cloth):
    """One fold of the flat cloth, no noise: both sides move rigidly in the plane, so every edge
    that does not cross the fold line keeps its xy length, and its 3D length too unless the
    folded layer overhangs the cloth below (it then steps down to the table by one layer gap);
    crossing edges (the crease) never stretch by more than the layer gap."""
    flat, edges = cloth
    obs, goal, _ = _batch(flat, SINGLE, b=128)
    rest = _lengths(obs, edges)
    new = _lengths(goal, edges)
    moved = np.linalg.norm(goal[..., :2] - obs[..., :2], axis=-1) > 1e-6  # (B, N)
    crosses = moved[:, edges[:, 0]] != moved[:, edges[:, 1]]
    assert crosses.any(axis=1).all()  # every sample folds something
    same = ~crosses
    rest_xy, new_xy = _lengths(obs[..., :2], edges), _lengths(goal[..., :2], edges)
    assert np.abs(new_xy - rest_xy)[same].max() < 1e-5
    step = np.sqrt(rest**2 + SINGLE.layer_gap**2) - rest
    assert (np.abs(new - rest) <= step + 1e-5)[same].all()
    assert np.mean(np.abs(new - rest)[same] < 1e-5) > 0.99
    assert (new - rest)[crosses].max() <= SINGLE.layer_gap + 1e-5
    # Folded fractions cover the configured range: small corner folds up to half folds.
    frac = moved.mean(1)
    assert frac.min() < 0.06 and frac.max() > 0.4 and frac.max() <= 0.55


def test_noise_changes_edge_lengths_within_its_bound(cloth):
    flat, edges = cloth
    cfg = dataclasses.replace(SINGLE, noise=0.002)
    obs, goal, _ = _batch(flat, cfg, b=128)
    clean_obs, clean_goal, _ = _batch(flat, SINGLE, b=128)
    np.testing.assert_array_equal(obs, clean_obs)  # a flat start state has no noise
    rest = _lengths(obs, edges)
    moved = np.linalg.norm(clean_goal[..., :2] - obs[..., :2], axis=-1) > 1e-6
    same = moved[:, edges[:, 0]] == moved[:, edges[:, 1]]
    strain = np.abs(_lengths(goal, edges) - rest) / rest
    assert strain[same].max() <= noise_strain_bound(cfg)
    assert strain[same].max() > 1e-4  # the noise is there: not exactly piecewise rigid


def test_compositions_and_folded_starts(cloth):
    flat, edges = cloth
    cfg = ProceduralConfig(obs_folds=(0, 0, 1), goal_folds=(0, 0, 1), noise=0.0)
    obs, goal, _ = _batch(flat, cfg, b=32)
    # A folded start: layers above the first (z beyond one layer gap over the table).
    assert (obs[..., 2].max(1) > cfg.settled_z + 1.5 * cfg.layer_gap).all()
    # Three more folds stack more layers, and the footprint shrinks.
    assert (goal[..., 2].max(1) >= obs[..., 2].max(1)).all()
    span = lambda x: np.ptp(x[..., 0], axis=1) * np.ptp(x[..., 1], axis=1)  # noqa: E731
    assert np.median(span(goal) / span(obs)) < 0.6
    # The sides of each fold move rigidly in the plane: most edges keep their xy length.
    d = np.abs(_lengths(goal[..., :2], edges) - _lengths(obs[..., :2], edges))
    assert np.mean(d < 1e-5) > 0.8


@pytest.mark.parametrize("kind", ["side", "corner"])
def test_side_and_corner_folds(cloth, kind):
    """A side fold folds whole rows or columns of the grid; a corner fold exactly one corner."""
    flat, _ = cloth
    weights = (0, 0, 1) if kind == "side" else (0, 1, 0)
    cfg = dataclasses.replace(SINGLE, fold_types=weights, jitter_deg=0.0)
    obs, goal, _ = _batch(flat, cfg, b=32)
    moved = np.linalg.norm(goal[..., :2] - obs[..., :2], axis=-1) > 1e-6
    moved = moved.reshape(-1, GRID, GRID)
    corners = moved[:, [0, 0, -1, -1], [0, -1, 0, -1]].sum(1)
    if kind == "side":
        rows = (moved.all(2) | ~moved.any(2)).all(1)
        cols = (moved.all(1) | ~moved.any(1)).all(1)
        assert (rows | cols).all()
        assert (corners == 2).all()
    else:
        assert (corners == 1).all()


def _picks(flat, cfg, b=32, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), b)
    return tuple(np.asarray(x) for x in procedural_pick_samples(keys, jnp.asarray(flat), GRID, cfg))


def test_pick_samples_are_one_fold_with_the_grasp_that_makes_it(cloth):
    flat, _ = cloth
    cfg = ProceduralConfig(fraction=(0.1, 0.6), corner_fraction=(0.1, 0.6))
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    obs, goal, pv, arms = (np.asarray(x) for x in procedural_pick_samples(keys, flat, GRID, cfg))
    # The same observation and goal as a one-fold procedural sample of the same key.
    one = dataclasses.replace(cfg, goal_folds=(1.0, 0.0, 0.0))
    o1, g1 = procedural_samples(keys, jnp.asarray(flat), GRID, one)
    np.testing.assert_array_equal(obs, np.asarray(o1))
    np.testing.assert_array_equal(goal, np.asarray(g1))
    assert pv.dtype == np.int32 and pv.shape == arms.shape == (64, 2)
    np.testing.assert_array_equal(arms, pv >= 0)
    assert arms[:, 0].all() and 0 < arms[:, 1].sum() < 64
    flow = np.linalg.norm(goal[..., :2] - obs[..., :2], axis=-1)  # (B, N)
    b = np.arange(64)
    # Pick 1 moves with the fold, and no vertex moves much farther than it (the tip is the
    # deepest vertex past the line; a reflection moves a vertex by twice its depth, and the
    # smooth noise by a few mm).
    assert (flow[b, pv[:, 0]] > 0.01).all()
    assert (flow[b, pv[:, 0]] >= flow.max(1) - 0.01).all()
    # Pick 2, where there is one, moves at least half as far and lies 8 cm or more away.
    two = arms[:, 1]
    assert (flow[two, pv[two, 1]] >= 0.5 * flow[two, pv[two, 0]] - 0.005).all()
    sep = np.linalg.norm(obs[two, pv[two, 0], :2] - obs[two, pv[two, 1], :2], axis=-1)
    assert (sep >= 0.08 - 0.005).all()


@pytest.mark.parametrize("kind", ["side", "corner"])
def test_pick_samples_grasp_a_side_by_its_corners_and_a_corner_fold_by_its_corner(cloth, kind):
    flat, _ = cloth
    weights = (0, 0, 1) if kind == "side" else (0, 1, 0)
    cfg = dataclasses.replace(
        SINGLE, fold_types=weights, jitter_deg=0.0, corner_fraction=(0.1, 0.4)
    )
    _, _, pv, arms = _picks(flat, cfg)
    corners = {0, GRID - 1, GRID * (GRID - 1), GRID * GRID - 1}
    if kind == "side":
        assert arms.all()
        assert all(int(a) in corners and int(c) in corners for a, c in pv)
        i, j = np.divmod(pv, GRID)
        assert ((i[:, 0] == i[:, 1]) | (j[:, 0] == j[:, 1])).all()  # the two ends of one side
    else:
        assert not arms[:, 1].any()
        assert all(int(a) in corners for a in pv[:, 0])


def test_rotated_goals_keep_their_shape(cloth):
    flat, _ = cloth
    cfg = ProceduralConfig(rotate_fraction=1.0)
    _, plain, _ = _batch(flat, ProceduralConfig(), b=8)
    obs, rot, _ = _batch(flat, cfg, b=8)
    for a, b in zip(plain, rot, strict=True):
        assert float(aligned_distance(a, b)) < 0.05  # mm: the same fold, rotated and relabelled
    assert np.abs(rot - plain).max() > 0.01


def test_fixed_key_fixed_sample(cloth):
    flat, _ = cloth
    a = _batch(flat, ProceduralConfig(), b=16, seed=3)
    b = _batch(flat, ProceduralConfig(), b=16, seed=3)
    c = _batch(flat, ProceduralConfig(), b=16, seed=4)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert np.abs(a[1] - c[1]).max() > 0.01


def test_samples_inside_jit(cloth):
    flat, _ = cloth
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    f = jax.jit(lambda k, x: procedural_samples(k, x, GRID, ProceduralConfig()))
    obs, goal = f(keys, jnp.asarray(flat))
    assert obs.shape == goal.shape == (4, GRID * GRID, 3)


@pytest.mark.parametrize(
    "field,value",
    [
        ("fraction", (0.0, 0.5)),
        ("fraction", (0.2, 1.0)),
        ("corner_fraction", (0.6, 0.3)),
        ("rotate_fraction", 1.5),
        ("noise", float("nan")),
        ("obs_folds", (0.0, 0.0, 0.0)),
        ("fold_types", (1.0, -1.0, 1.0)),
        ("pick_band", -0.01),
        ("pick_separation", float("inf")),
    ],
)
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=field):
        ProceduralConfig(**{field: value})


def test_bad_inputs_raise(cloth):
    flat, _ = cloth
    kw = dict(batch_size=2, grid=GRID, cfg=ProceduralConfig())
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="at least 4 vertices"):
        procedural_batch(key, np.zeros((0, 3), np.float32), **kw)
    bad = flat.copy()
    bad[5, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        procedural_batch(key, bad, **kw)
    with pytest.raises(ValueError, match="grid"):
        procedural_batch(key, flat[:100], **kw)
    with pytest.raises(ValueError, match="batch_size"):
        procedural_batch(key, flat, batch_size=0, grid=GRID, cfg=ProceduralConfig())
    keys = jax.random.split(key, 2)  # the pick samples refuse the same inputs
    with pytest.raises(ValueError, match="NaN"):
        procedural_pick_samples(keys, bad, GRID, ProceduralConfig())
    with pytest.raises(ValueError, match="grid"):
        procedural_pick_samples(keys, flat[:100], GRID, ProceduralConfig())
    with pytest.raises(TypeError, match="ProceduralConfig"):
        procedural_pick_samples(keys, flat, GRID, {"fraction": (0.1, 0.5)})
    with pytest.raises(ValueError, match="unknown procedural field"):
        procedural_config({"fractions": [0.1, 0.5]})
    assert procedural_config({"fraction": [0.2, 0.4]}).fraction == (0.2, 0.4)


def test_flownet_learns_folds_from_procedural_data_alone(tmp_path, capsys):
    """The default FlowNet (the paper's architecture, experiments/procedural.py), trained for
    400 steps of batch 8 on procedural folds only, beats zero flow on the committed simulator
    goal set by a wide margin: at most 0.75 x the zero-flow error (21.7 mm). A 600-step run
    (`ffan train --config procedural --stage flownet --run-dir DIR --set flownet.steps=600
    --set flownet.warmup_steps=100 --set flownet.eval_every=100`) measured 13.83 mm at its
    step 400 and 11.24 mm (0.52 x) at its end."""
    cfg = apply_overrides(
        load_config(os.path.join(ROOT, "experiments", "procedural.py")),
        ["flownet.steps=400", "flownet.warmup_steps=100", "flownet.eval_every=400"],
    )
    cfg["data"]["dir"] = str(tmp_path / "no-dataset")  # none needed
    cfg["data"]["goals_dir"] = os.path.join(ROOT, "datasets", "goals")
    val = train_stage(cfg, str(tmp_path / "run"), "flownet", progress=False)
    # Without the dataset's validation split the run says so (its val rows hold the goal
    # pairs' metrics alone).
    assert "no validation split at" in capsys.readouterr().err
    assert val["aligned_zero_flow_mm"] == pytest.approx(21.68, abs=0.01)
    assert val["aligned_flow_error_mm"] <= 0.75 * val["aligned_zero_flow_mm"], val
