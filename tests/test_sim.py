"""Simulator behaviour: folds land where asked, state round-trips, bad input raises."""

from pathlib import Path

import numpy as np
import pytest

from ffan_jax.sim import (
    LEGACY_OVERRIDES,
    STABILITY_OVERRIDES,
    ClothConfig,
    ClothSim,
    SimulationDiverged,
    build_mjcf,
    corner_indices,
    diagonal_fold_action,
    half_fold_action,
)
from ffan_jax.sim.cloth import config_overrides, simulator_record


def test_mesh_layout(sim25):
    n = 25
    x = sim25.flat_positions
    assert x.shape == (n * n, 3)
    # vertex k = i * n + j: i walks x, j walks y.
    assert np.allclose(x[1] - x[0], [0, 0.29 / (n - 1), 0], atol=1e-9)
    assert np.allclose(x[n] - x[0], [0.29 / (n - 1), 0, 0], atol=1e-9)
    assert np.allclose(x[:, :2].min(0), [-0.145, -0.145]) and np.allclose(
        x[:, :2].max(0), [0.145, 0.145]
    )
    e, t = sim25.edges, sim25.triangles
    assert e.shape == (1776, 2) and t.shape == (1152, 3)
    assert e.min() == 0 and e.max() == n * n - 1
    # Every edge joins grid neighbours (including the triangulation diagonal).
    lengths = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    assert lengths.max() < 0.29 / (n - 1) * 1.5


def test_half_fold_lands_corners(sim25):
    sim25.reset()
    flat = sim25.positions()
    pick, place = half_fold_action(25)
    res = sim25.pick_and_place(pick, place)
    x = sim25.positions()
    assert res.stable and res.settled
    assert list(res.grasped) == list(pick)
    err = np.linalg.norm(x[pick] - flat[place], axis=1)
    assert np.all(err < 0.015), err
    i = np.arange(625) // 25
    folded, bottom = i < 12, i > 12
    # The folded half now lies over the other half, and above it.
    assert np.mean(x[folded, 0] > -0.01) > 0.95
    assert x[folded, 2].mean() > x[bottom, 2].mean() + 0.002
    assert x[:, 2].max() < 0.02 and x[:, 2].min() > -0.002
    # min_z is the lowest vertex at any step, so never above the final lowest one.
    assert -0.003 < res.min_z <= x[:, 2].min()


def test_diagonal_fold(sim25):
    sim25.reset()
    flat = sim25.positions()
    pick, place = diagonal_fold_action(25)
    res = sim25.pick_and_place(pick, place)
    x = sim25.positions()
    assert list(res.grasped) == [pick[0], -1]
    assert np.linalg.norm(x[pick[0]] - flat[place[0]]) < 0.015
    # Vertices on the picked side of the diagonal (i + j < n - 1) now lie beyond it, on top.
    i, j = np.divmod(np.arange(625), 25)
    moved = i + j < 20
    assert np.mean(x[moved, 0] + x[moved, 1] > -0.01) > 0.9
    assert x[moved, 2].mean() > x[i + j > 28, 2].mean() + 0.002
    assert x[:, 2].max() < 0.02


def test_point_actions_snap_to_vertices(sim25):
    sim25.reset()
    c = corner_indices(25)
    flat = sim25.positions()
    pick = np.stack([flat[c["x-y-"]] + [0.003, 0.002, 0.0], [np.nan] * 3])
    place = np.stack([[0.0, 0.0, 0.0], [np.nan] * 3])
    res = sim25.pick_and_place(pick, place)
    assert list(res.grasped) == [c["x-y-"], -1]
    # One corner to the centre: it travels 205 mm; the drape carries it a little past the target.
    assert np.linalg.norm(sim25.positions()[c["x-y-"], :2]) < 0.03


def _live_and_restored_folds(sim: ClothSim) -> list[np.ndarray]:
    """Positions after a half fold of the diagonally folded cloth: continued live from the
    moment of saving, restored in the same simulator, and restored in a fresh one."""
    sim.reset()
    sim.pick_and_place(*diagonal_fold_action(sim.cfg.grid))
    start = sim.get_state()
    pick, place = half_fold_action(sim.cfg.grid)
    sim.pick_and_place(pick, place)
    runs = [sim.positions()]
    for other in (sim, ClothSim(sim.cfg)):
        other.set_state(start)
        other.pick_and_place(pick, place)
        runs.append(other.positions())
    # The fold really moved the cloth (the comparison is not between unchanged states).
    sim.set_state(start)
    assert np.abs(runs[0] - sim.positions()).max() > 0.1
    return runs


def test_save_restore_reproduces_fold_exactly(sim25):
    """A run continued live from a saved folded state and runs restored from that save (here or
    in a fresh simulator) fold bit for bit identically."""
    live, restored, fresh = _live_and_restored_folds(sim25)
    np.testing.assert_array_equal(live, restored)
    np.testing.assert_array_equal(live, fresh)


@pytest.mark.slow
def test_save_restore_reproduces_fold_exactly_40():
    """The same identity at 40 x 40 (4 ms steps, near-hard edges)."""
    live, restored, fresh = _live_and_restored_folds(ClothSim(ClothConfig(grid=40)))
    np.testing.assert_array_equal(live, restored)
    np.testing.assert_array_equal(live, fresh)


def test_positions_are_current_after_an_action(sim25):
    """After pick_and_place, positions() are those of the final qpos (what set_state of the
    same state gives), not those of the step before."""
    sim25.reset()
    sim25.pick_and_place(*diagonal_fold_action(25))
    live = sim25.positions()
    sim25.set_state(sim25.get_state())
    np.testing.assert_array_equal(live, sim25.positions())


def test_state_includes_grasps_and_mocap(sim25):
    """A state saved mid-carry restores the active grasp and gripper poses."""
    sim25.reset()
    saved = {}

    def grab(phase, i, n):
        if phase == "carry" and i == 10:
            saved["state"] = sim25.get_state()
            saved["eq"] = sim25.data.eq_active.copy()
            saved["mocap"] = sim25.data.mocap_pos.copy()
            saved["target"] = sim25.model.eq_obj2id.copy()
            for _ in range(20):
                sim25._step("test")
            saved["after"] = sim25.positions()

    sim25.pick_and_place(*half_fold_action(25), on_step=grab)
    sim25.reset()
    sim25.model.eq_obj2id[sim25._grasp_eq] = 0
    sim25.set_state(saved["state"])
    np.testing.assert_array_equal(sim25.data.eq_active, saved["eq"])
    np.testing.assert_array_equal(sim25.data.mocap_pos, saved["mocap"])
    np.testing.assert_array_equal(sim25.model.eq_obj2id, saved["target"])
    for _ in range(20):
        sim25._step("test")
    np.testing.assert_array_equal(sim25.positions(), saved["after"])


def test_reset_to_positions(sim25):
    sim25.reset()
    target = sim25.flat_positions + [0.01, -0.02, 0.0]
    sim25.reset(target)
    np.testing.assert_allclose(sim25.positions(), target, atol=1e-12)
    sim25.reset()
    np.testing.assert_allclose(sim25.positions(), sim25.flat_positions)


@pytest.mark.parametrize(
    "pick, place, match",
    [
        (np.zeros((3, 3)), np.zeros((3, 3)), "shape"),
        (np.zeros((2, 3)), np.zeros((2, 2)), "differ"),
        (np.array([[np.nan, 0, 0], [0.1, np.inf, 0]]), np.zeros((2, 3)), "NaN or inf"),
        (np.array([[0.9, 0, 0], [np.nan] * 3]), np.zeros((2, 3)), "workspace"),
        (np.array([[0.0, 0.0, 0.2], [np.nan] * 3]), np.zeros((2, 3)), "from the cloth"),
        (np.full((2, 3), np.nan), np.zeros((2, 3)), "at least one arm"),
        (np.array([0, 0]), np.array([5, 6]), "same vertex"),
        (np.array([0, 9999]), np.array([5, 6]), "vertex indices"),
        (np.array([0.5, 1.0]), np.array([5, 6]), "integers"),
    ],
)
def test_bad_actions_raise(sim25, pick, place, match):
    sim25.reset()
    before = sim25.get_state()
    with pytest.raises(ValueError, match=match):
        sim25.pick_and_place(pick, place)
    # Nothing moved: a rejected action leaves the state untouched.
    np.testing.assert_array_equal(sim25.get_state(), before)


def test_bad_reset_and_state_raise(sim25):
    with pytest.raises(ValueError, match="shape"):
        sim25.reset(np.zeros((10, 3)))
    bad = sim25.flat_positions.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sim25.reset(bad)
    with pytest.raises(ValueError, match="state must have shape"):
        sim25.set_state(np.zeros(7))
    with pytest.raises(ValueError, match="grid"):
        ClothConfig(grid=2)


def test_divergence_is_reported(sim25):
    """A cloth pushed through the table is reported by name, not returned. (Today's table
    contact pushes a cloth put 5 cm under it back up within the guard's 10 steps, so this
    half runs on the legacy simulator's softer one.)"""
    legacy = ClothSim(ClothConfig(grid=25, **LEGACY_OVERRIDES))
    below = legacy.flat_positions.copy()
    below[:, 2] = -0.05
    legacy.reset(below)
    with pytest.raises(SimulationDiverged, match="through the table"):
        legacy.pick_and_place(np.array([0, -1]), np.array([600, -1]))
    legacy.close()
    sim25.data.qvel[:] = 500.0
    with pytest.raises(SimulationDiverged, match="velocity|acceleration|aborted|table"):
        sim25.pick_and_place(np.array([0, -1]), np.array([600, -1]))
    sim25.reset()


def test_depth_deprojection_recovers_flat_cloth(sim25):
    sim25.reset()
    size = 200
    depth = sim25.render_depth(size)
    cam = sim25.camera(size)
    x = sim25.positions()
    uv, _ = cam.project(x)
    # Edge vertices lie on the cloth's rendered border: sample the pixel half a pixel inward.
    inward = uv - 0.5 * np.sign(uv - size / 2)
    rows, cols = np.floor(inward[:, 1]).astype(int), np.floor(inward[:, 0]).astype(int)
    d = depth[rows, cols]
    assert np.all(d > 0), "every vertex projects onto a cloth pixel"
    centres = np.stack([cols + 0.5, rows + 0.5], axis=1)
    back = cam.deproject(centres, d)
    px = cam.pixel_size_at_table
    assert np.abs(back[:, :2] - x[:, :2]).max() < px
    # Depth sees the top of the cloth's contact shell (radius above the vertex).
    assert np.abs(back[:, 2] - x[:, 2]).max() < sim25.cfg.radius + px
    # Background (table) is 0, and the cloth covers about the expected area.
    cloth_area = (depth > 0).sum() * px**2
    assert abs(cloth_area - 0.29**2) / 0.29**2 < 0.15
    # Pixels and vertices agree: deprojected cloth pixels lie within the cloth square.
    pts, _ = cam.deproject_image(depth)
    assert np.abs(pts[:, :2]).max() < 0.145 + 2 * px


def test_camera_round_trip():
    from ffan_jax.sim import Camera

    cam = Camera.top_down(0.65, 45.0, 200)
    rng = np.random.default_rng(0)
    p = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.1], size=(50, 3))
    uv, d = cam.project(p)
    np.testing.assert_allclose(cam.deproject(uv, d), p, atol=1e-12)
    # FFN's camera: about 2.7 mm per pixel on the table at 200 px.
    assert abs(cam.pixel_size_at_table - 0.0027) < 2e-4


@pytest.mark.slow
@pytest.mark.parametrize("grid", [40, 47])
def test_half_fold_fine_grid(grid):
    """FFN's particle count folds too (4 ms steps and near-hard edges; about 20 s a fold)."""
    sim = ClothSim(ClothConfig(grid=grid))
    flat = sim.positions()
    pick, place = half_fold_action(grid)
    res = sim.pick_and_place(pick, place)
    x = sim.positions()
    assert res.stable
    err = np.linalg.norm(x[pick] - flat[place], axis=1)
    assert np.all(err < 0.015), err
    assert x[:, 2].max() < 0.02


SWEEP_937 = Path(__file__).parent / "data" / "sweep_action_937.npz"


def _replay_937(**overrides):
    """The state before the 1,000-action sweep's action 937 (a uniform two-arm drag from the
    third state of an episode) and that action, saved with get_state by the simulator revision
    in which it diverged ("cloth went through the table (z=-10.6 mm) during hold")."""
    d = np.load(SWEEP_937)
    sim = ClothSim(ClothConfig(grid=int(d["grid"]), **overrides))
    sim.set_state(d["state"])
    return sim, sim.pick_and_place(d["pick"], d["place"])


def test_sweep_action_937_replays_without_diverging_with_the_legacy_simulator():
    sim, res = _replay_937(**LEGACY_OVERRIDES)
    assert res.stable and list(res.grasped) == [618, 549]
    assert np.isfinite(sim.positions()).all()
    assert res.min_z > sim.cfg.min_z  # above the divergence guard at every step
    sim.close()


@pytest.mark.xfail(
    strict=True,
    reason="known: with the simulator before the stability settings the replay dips to "
    "-3.24 mm while the stretched cloth springs back after release, against issue 15's 3 mm "
    "(docs/simulator.md, Known limits)",
)
def test_sweep_action_937_stays_within_3_mm_with_the_legacy_simulator():
    sim, res = _replay_937(**LEGACY_OVERRIDES)
    sim.close()
    assert res.min_z >= -0.003, res.min_z


def test_sweep_action_937_stays_within_3_mm_of_the_table():
    """Issue 15, item 1: the action that diverged replays within 3 mm of the table."""
    sim, res = _replay_937()
    sim.close()
    # Its grasps pull about 0.05 N (0.050 N in the carry with sub-steps from 2.5 mm), under
    # the default 0.06 N limit: both hold, and the cloth stays within 3 mm of the table.
    assert list(res.grasped) == [618, 549] and res.stable and not res.slipped.any()
    assert res.min_z >= -0.003, res.min_z


def test_bench_sim_measures_its_folds_under_overrides_and_records_them():
    from ffan_jax.sim.bench import bench_sim

    (row,) = bench_sim(
        grids=(8,), repeats=1, workers=1, reference=False, sim_overrides={"speed": 1.0}
    )
    assert row["sim_overrides"] == {"speed": 1.0} and row["grid"] == 8
    assert row["steps_per_fold"] > 0 and np.isfinite(row["corner_error_mm_max"])
    (plain,) = bench_sim(grids=(8,), repeats=1, workers=1, reference=False)
    assert "sim_overrides" not in plain
    assert row["steps_per_fold"] < plain["steps_per_fold"]  # twice the gripper speed
    with pytest.raises(ValueError, match="grid"):
        next(bench_sim(grids=(8,), sim_overrides={"grid": 9}))


def test_vertical_drag_damps_the_fall_only():
    """A cloth lifted 20 cm falls as implicit Euler with a linear z drag predicts, and the
    drag acts on z alone: a horizontal slide is not slowed."""
    rate = 35.0
    sims = {r: ClothSim(ClothConfig(grid=8, vertical_drag=r)) for r in (0.0, rate)}
    for r, sim in sims.items():
        m = sim.model
        dof = m.jnt_dofadr[m.body_jntadr[sim._vert_body]]
        mass = m.body_mass[sim._vert_body]
        np.testing.assert_allclose(m.dof_damping[dof + 2], mass * r)
        assert not m.dof_damping[dof].any() and not m.dof_damping[dof + 1].any()
        sim.reset(sim.flat_positions + [0.0, 0.0, 0.2])
        for _ in range(15):
            sim._step("fall")
    dt, g = sims[rate].cfg.resolved_timestep, 9.81
    v = 0.0
    for _ in range(15):
        v = (v - g * dt) / (1 + rate * dt)
    vz = {r: s.data.qvel.reshape(-1, 3)[:, 2] for r, s in sims.items()}
    np.testing.assert_allclose(vz[rate], v, rtol=0.02)
    assert vz[0.0].mean() < 3 * v  # without drag it falls at least three times as fast
    # A sideways push: the drag leaves it alone.
    for sim in sims.values():
        sim.reset(sim.flat_positions + [0.0, 0.0, 0.2])
        sim.data.qvel[:] = np.tile([0.3, 0.0, 0.0], sim.num_vertices)
        sim._step("slide")
    vx = [s.data.qvel.reshape(-1, 3)[:, 0].mean() for s in sims.values()]
    assert vx[0] == pytest.approx(vx[1], rel=1e-6)
    with pytest.raises(ValueError, match="vertical_drag"):
        ClothConfig(vertical_drag=-1.0)
    with pytest.raises(ValueError, match="vertical_drag"):
        ClothConfig(vertical_drag=float("nan"))


def test_table_solimp_takes_priority_on_the_table_only():
    import mujoco

    from ffan_jax.sim.cloth import config_overrides

    over = config_overrides(["table_solimp=0.95,0.99,0.001"])
    assert over == {"table_solimp": (0.95, 0.99, 0.001)}
    for cfg, prio, imp in (
        (ClothConfig(grid=6, **LEGACY_OVERRIDES), 0, (0.9, 0.95, 0.001)),
        (ClothConfig(grid=6), 1, (0.97, 0.995, 0.001)),
        (ClothConfig(grid=6, **over), 1, (0.95, 0.99, 0.001)),
    ):
        m = ClothSim(cfg).model
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
        assert m.geom_priority[g] == prio
        np.testing.assert_allclose(m.geom_solimp[g, :3], imp)
        np.testing.assert_allclose(m.flex_solimp[0, :3], cfg.solimp)  # the cloth's own


def test_a_limit_no_grasp_reaches_leaves_the_fold_bit_for_bit():
    """A half fold pulls 0.037 N at most (12 x 12): under the stability settings it lands on
    the same bits with grasps that let go above 0.05 N as above 0.06 N (docs/simulator.md, "A
    grasp limit of 0.06 N": why the half folds were not measured again)."""
    ends = []
    for limit in (0.05, STABILITY_OVERRIDES["grasp_max_force"]):
        sim = ClothSim(ClothConfig(grid=12, **{**STABILITY_OVERRIDES, "grasp_max_force": limit}))
        assert not sim.pick_and_place(*half_fold_action(12)).slipped.any()
        ends.append(sim.positions())
        sim.close()
    assert STABILITY_OVERRIDES["grasp_max_force"] != 0.05
    np.testing.assert_array_equal(ends[0], ends[1])


def test_a_grasp_pulled_too_hard_slips():
    """Arms dragging two corners 1.2 m apart, beyond the cloth's 0.4 m diagonal: with a force
    limit both grasps let go (and the cloth is not stretched across the table); without one
    they hold. A half fold pulls less than the stability settings' limit, so it never slips
    (from 12 x 12 up, 0.037 N there; an 8 x 8 cloth's heavy vertices pull 0.12 N)."""
    g = 12
    pick = np.array([0, g * g - 1])
    for limit in (STABILITY_OVERRIDES["grasp_max_force"], np.inf):
        sim = ClothSim(ClothConfig(grid=g, grasp_max_force=limit))
        x = sim.positions()
        place = np.array([[-0.42, -0.42, 0.0], [0.42, 0.42, 0.0]])
        held = []  # the grasped corners' distance at each step of the hold

        def at_hold(phase, i, n, sim=sim, held=held):
            if phase == "hold":
                held.append(np.linalg.norm(np.subtract(*sim.positions()[pick])))

        res = sim.pick_and_place(x[pick], place, on_step=at_hold)
        if limit < np.inf:
            assert res.slipped.all() and max(held) < 0.5, (res.slipped, held)
        else:
            assert not res.slipped.any() and min(held) > 0.8, held
        sim.reset()
        p, q = half_fold_action(g)
        assert not sim.pick_and_place(p, q).slipped.any()
        sim.close()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="grasp_max_force"):
            ClothConfig(grasp_max_force=bad)
    # The default is the stability settings' limit from 12 x 12 up, none below.
    assert ClothConfig(grid=12).resolved_grasp_max_force == STABILITY_OVERRIDES["grasp_max_force"]
    assert ClothConfig(grid=25).resolved_grasp_max_force == 0.06
    assert ClothConfig(grid=8).resolved_grasp_max_force == np.inf
    assert ClothConfig(grid=8, grasp_max_force=0.2).resolved_grasp_max_force == 0.2
    # The simulator's record (a dataset's key) holds the limit in force, not None.
    assert simulator_record(ClothConfig(grid=25))["grasp_max_force"] == 0.06
    assert simulator_record(ClothConfig(grid=8))["grasp_max_force"] == np.inf
    assert simulator_record(ClothConfig(grid=25)) == simulator_record(
        ClothConfig(grid=25, grasp_max_force=0.06)
    )


def test_sub_steps_split_a_fast_arrival_at_the_table_only(monkeypatch):
    """`substep_travel`: a cloth dropped 5 cm reaches the table at about 1 m/s, 8 mm in one
    8 ms step; the steps of its arrival are split (four 2 ms sub-steps at most) and it sinks
    less deep than with whole steps, while the fall high above the table and the resting cloth
    take whole steps; with the table's short contact time constant in the sub-steps
    (`substep_solref`) it stays above the table. All on the legacy simulator (no vertical drag,
    which would slow the fall to 0.2 m/s); with today's defaults the drop stays above the
    table too. A split step moves the grippers to their target too, through the points in
    between."""
    on = {**LEGACY_OVERRIDES, "substep_travel": 0.0015, "substep_band": 0.006}
    stiff = {**on, "substep_solref": (0.004, 1.0)}
    deep = {}
    for name, kw in (("whole", LEGACY_OVERRIDES), ("split", on), ("stiff", stiff)):
        sim = ClothSim(ClothConfig(grid=8, **kw))
        sim.reset(sim.flat_positions + [0.0, 0.0, 0.05])
        sim._min_z, splits = np.inf, []
        for _ in range(40):  # 0.32 s: the fall takes about 0.1 s, then the cloth rests
            before = sim.substeps_taken
            sim._step("fall")
            splits.append(sim.substeps_taken - before)
        deep[name] = sim._min_z
        if name == "whole":
            assert not any(splits)
        else:
            assert 1 <= sum(splits) <= 5, splits
            assert not any(splits[:5]) and not any(splits[-20:]), splits  # high up; at rest
            assert sim._substeps() == 1
        # Whole steps keep the table's own solref, whatever the sub-steps took.
        np.testing.assert_array_equal(sim.model.geom_solref[sim._table], sim.cfg.solref)
        sim.close()
    assert deep["whole"] < -0.004 and deep["split"] > deep["whole"] + 0.001, deep
    # With a 4 ms contact time constant in the sub-steps (`substep_solref`) the arrival at
    # about 1 m/s stops within the vertices' 2 mm contact radius: the overshoot of a critically
    # damped contact is about v x tau / e (7 mm at 0.02 s, 1.5 mm at 0.004 s).
    assert deep["stiff"] > 0.0 and deep["stiff"] > deep["split"] + 0.003, deep
    sim = ClothSim(ClothConfig(grid=8))
    sim.reset(sim.flat_positions + [0.0, 0.0, 0.05])
    sim._min_z = np.inf
    for _ in range(40):
        sim._step("fall")
    assert sim._min_z > 0.0, sim._min_z
    sim.close()
    # A state saved just before the arrival, continued live and restored in a fresh simulator:
    # the same steps split, bit for bit the same positions (a rule that read the heights from
    # flexvert_xpos, one step old after mj_step but current after set_state, split one more).
    runs = []
    for _ in range(2):
        sim = ClothSim(ClothConfig(grid=8, **on))
        if not runs:
            sim.reset(sim.flat_positions + [0.0, 0.0, 0.05])
            for _ in range(10):
                sim._step("fall")
            saved = sim.get_state()
        else:
            sim.set_state(saved)
        before = sim.substeps_taken
        for _ in range(20):
            sim._step("fall")
        runs.append((sim.substeps_taken - before, sim.positions()))
        sim.close()
    assert runs[0][0] >= 1 and runs[0][0] == runs[1][0], runs
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    # The grippers reach their target in a split step.
    sim = ClothSim(ClothConfig(grid=8, substep_travel=1e-6, substep_band=1.0))
    sim.data.qvel[sim._zdof] = -0.5
    target = sim.data.mocap_pos[sim._mocap] + [[0.01, 0.0, 0.0], [0.0, -0.02, 0.0]]
    seen = []
    import mujoco

    mj_step = mujoco.mj_step

    def spy(m, d):
        seen.append(d.mocap_pos[sim._mocap].copy())
        mj_step(m, d)

    monkeypatch.setattr(mujoco, "mj_step", spy)
    sim._step("test", target)
    monkeypatch.undo()
    assert len(seen) == 4 and sim.model.opt.timestep == sim._dt
    np.testing.assert_allclose(seen[-1], target)
    np.testing.assert_allclose(seen[0], target - [[0.0075, 0.0, 0.0], [0.0, -0.015, 0.0]])
    for bad in (
        {"substep_travel": 0.0},
        {"substep_band": -1.0},
        {"max_substeps": 0},
        {"substep_solref": (0.0, 1.0)},
        {"substep_solref": (0.004, float("nan"))},
        {"substep_solref": (0.004,)},
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ClothConfig(**bad)
    # docs/simulator.md's $FIRST (the first stability settings on today's defaults) builds
    # the very model of the first settings, which were the legacy simulator with three
    # settings: the sub-step fields are inert without sub-steps.
    first = {
        **LEGACY_OVERRIDES,
        "vertical_drag": 50.0,
        "table_solimp": (0.95, 0.99, 0.001),
        "grasp_max_force": 0.05,
    }
    again = config_overrides(
        ["table_solimp=0.95,0.99,0.001", "substep_travel=inf", "substep_solref=0.02,1"]
    )
    assert build_mjcf(ClothConfig(**again)) == build_mjcf(ClothConfig(**first))
    assert ClothSim(ClothConfig(grid=8, **again))._substeps() == 1
