"""Committed goal sets: what they hold, and that a fresh build reproduces them."""

import filecmp
import os

import numpy as np
import pytest

from ffan_jax.data.goals import (
    GOAL_SETS,
    ROTATION_RANGES,
    _execute,
    build_goal_sets,
    goal_set_from_scripts,
    load_goal_set,
    rotated,
    scripted_goals,
)
from ffan_jax.data.shards import ShardError
from ffan_jax.sim import ClothConfig, ClothSim

ROOT = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "datasets", "goals"
)


def _load(name):
    return load_goal_set(os.path.join(ROOT, f"{name}.npz"))


def test_aligned_set_contents():
    gs = _load("aligned")
    assert len(gs.names) == 40 and len(set(gs.names)) == 40
    families = {
        "one-corner-in",
        "opposite-corners-in",
        "triangle",
        "half-fold",
        "double-corner",
        "side-fold",
        "corner-to-edge",
    }
    assert all(any(str(n).startswith(f) for n in gs.names) for f in families)
    assert gs.start.shape == (40, 625, 3) and gs.goals.shape == (40, 1, 625, 3)
    assert np.all(gs.num_steps == 1) and np.all(gs.rotation_deg == 0)
    # Every goal moved the cloth, and every start is the flat cloth.
    assert np.all(np.abs(gs.final_goals - gs.start).max(axis=(1, 2)) > 0.02)
    assert np.ptp(gs.start[:, :, 2]) < 1e-6


@pytest.mark.parametrize("name", ["easy", "medium", "hard"])
def test_rotated_sets_follow_their_ranges(name):
    aligned, gs = _load("aligned"), _load(name)
    lo, hi = ROTATION_RANGES[name]
    assert np.all((gs.rotation_deg >= lo) & (gs.rotation_deg <= hi))
    assert np.abs(gs.translation).max() <= 0.02
    np.testing.assert_array_equal(gs.names, aligned.names)
    np.testing.assert_array_equal(gs.start, aligned.start)
    # Each goal is the aligned goal moved rigidly in the plane: shape and heights unchanged.
    for g in range(0, 40, 7):
        a, b = aligned.final_goals[g], gs.final_goals[g]
        np.testing.assert_allclose(b[:, 2], a[:, 2], atol=1e-6)
        da = np.linalg.norm(a[:, None, :2] - a[None, :, :2], axis=-1)
        db = np.linalg.norm(b[:, None, :2] - b[None, :, :2], axis=-1)
        np.testing.assert_allclose(da, db, atol=2e-6)
    again = rotated(aligned, name)
    np.testing.assert_allclose(again.goals, gs.goals, atol=2e-6)
    np.testing.assert_array_equal(again.rotation_deg.astype(np.float32), gs.rotation_deg)


def test_multistep_set_has_subgoals():
    gs = _load("multistep")
    assert len(gs.names) >= 3 and np.all(gs.num_steps >= 2) and np.all(gs.num_steps <= 3)
    for g, k in enumerate(gs.num_steps):
        # Sub-goals differ from one another: every step did something.
        steps = gs.goals[g, :k]
        assert np.all(np.abs(np.diff(steps, axis=0)).max(axis=(1, 2)) > 0.01)


def test_committed_goals_match_a_fresh_simulation():
    """Re-simulate a few goals from their scripts; the committed positions agree exactly."""
    gs = _load("aligned")
    scripts = scripted_goals(25)
    sim = ClothSim(ClothConfig(grid=25))
    for g in (0, 17, 33):
        name = str(gs.names[g])
        start, goals, picks, places, verts = _execute(sim, scripts[name])
        np.testing.assert_array_equal(gs.final_goals[g], goals[-1].astype(np.float32))
        np.testing.assert_array_equal(gs.pick_vertex[g, 0], verts[0])


@pytest.mark.slow
def test_committed_files_equal_a_fresh_build(tmp_path):
    build_goal_sets(str(tmp_path))
    for name in (*GOAL_SETS, "config"):
        ext = "json" if name == "config" else "npz"
        assert filecmp.cmp(
            tmp_path / f"{name}.{ext}", os.path.join(ROOT, f"{name}.{ext}"), shallow=False
        ), name


def test_bad_goal_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="goals build"):
        load_goal_set(str(tmp_path / "none.npz"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(open(os.path.join(ROOT, "easy.npz"), "rb").read()[:1000])
    with pytest.raises(ShardError, match="bad.npz"):
        load_goal_set(str(bad))
    with pytest.raises(ValueError, match="unknown goal sets"):
        build_goal_sets(str(tmp_path), sets=("impossible",))


def test_goals_show_writes_png(tmp_path):
    from ffan_jax.cli import main

    out = tmp_path / "goals.png"
    assert main(["goals", "show", "--set", "hard", "--out", str(out), "--dir", ROOT]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_goal_set_from_scripts_matches_the_committed_fold(tmp_path):
    # A user's own script runs like the committed ones: the committed triangle, given as a
    # script, gives the committed goal (to its float32 storage), and the set round-trips
    # through a file. Bad scripts are refused before anything is simulated.
    name = "triangle-x-y-"
    gs = goal_set_from_scripts("mine", {name: scripted_goals(25)[name]})
    ref = _load("aligned")
    k = list(ref.names).index(name)
    assert gs.names.tolist() == [name] and gs.num_steps.tolist() == [1]
    np.testing.assert_array_equal(gs.pick_vertex[0, 0], ref.pick_vertex[k, 0])
    np.testing.assert_allclose(gs.final_goals[0], ref.final_goals[k], atol=1e-6)
    gs.save(str(tmp_path / "mine.npz"))
    back = load_goal_set(str(tmp_path / "mine.npz"))
    np.testing.assert_allclose(back.final_goals, gs.final_goals, atol=1e-6)
    with pytest.raises(ValueError, match="no scripts"):
        goal_set_from_scripts("empty", {})
    with pytest.raises(ValueError, match="no actions"):
        goal_set_from_scripts("x", {"g": []})
    with pytest.raises(ValueError, match=r"must lie in \[0, 25\)"):
        goal_set_from_scripts("x", {"g": [([(25, 0)], [(0.0, 0.0)])]})
    with pytest.raises(ValueError, match=r"must lie in \[0, 25\)"):
        goal_set_from_scripts("x", {"g": [([(-1, 0)], [(0.0, 0.0)])]})
    with pytest.raises(ValueError, match="1 or 2 picks"):
        goal_set_from_scripts("x", {"g": [([(0, 0), (0, 24)], [(0.0, 0.0)])]})
    with pytest.raises(ValueError, match="finite"):
        goal_set_from_scripts("x", {"g": [([(0, 0)], [(float("nan"), 0.0)])]})
    # Two corners dragged 1.2 m apart: the grasps let go, so there is no goal to keep.
    torn = [([(0, 0), (11, 11)], [(-0.42, -0.42), (0.42, 0.42)])]
    with pytest.raises(ValueError, match=r"goal 'torn', action 0: .* let go"):
        goal_set_from_scripts("x", {"torn": torn}, grid=12)
