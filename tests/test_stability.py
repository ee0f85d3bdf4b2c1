"""The simulator stability sweep: random actions from random folded states never diverge, and
every action's outcome is recorded."""

import pytest

from ffan_jax.data.stability import stability_sweep


def _check(res, n):
    assert res["actions"] == n == len(res["rows"])
    assert res["ok"] + res["diverged"] + res["invalid"] == n
    assert res["non_finite_states"] == 0
    assert res["from_folded_state"] > 0  # most actions start from a folded cloth
    assert res["min_z"] > -0.01  # nothing through the table
    for r in res["rows"]:
        assert (r["status"] == "ok") == (r["reason"] == "")
    assert res["diverged"] == 0, res["diverged_reasons"]


def test_a_sweep_runs_under_simulator_overrides_and_bad_ones_are_refused():
    from ffan_jax.sim.cloth import config_overrides

    over = config_overrides(["solref=0.02,0.7", "speed=1.0", "settle_max_steps=200"])
    assert over == {"solref": (0.02, 0.7), "speed": 1.0, "settle_max_steps": 200}
    assert isinstance(over["settle_max_steps"], int)
    # The overrides reach the simulator: a table guard 5 cm above the table trips on a flat cloth.
    res = stability_sweep(1, grid=25, workers=1, sim_overrides={"min_z": 0.05})
    assert res["sim_overrides"] == {"min_z": 0.05} and res["actions"] == 1
    assert res["diverged"] == 1 and "went through the table" in res["diverged_reasons"][0]
    assert res["completed"] == 0
    for bad, match in (
        (["nofield=1"], "numeric ClothConfig field"),
        (["cone=1"], "numeric ClothConfig field"),  # a string field
        (["self_collision=0"], "numeric ClothConfig field"),  # a bool
        (["speed="], "numeric ClothConfig field"),
        (["speed=fast"], "numbers only"),
        (["solref=0.02"], "wants 2 value"),
        (["speed=1,2"], "wants 1 value"),
        (["settle_max_steps=2.5"], "integer"),
        (["timestep=-1"], "timestep"),
    ):
        with pytest.raises(ValueError, match=match):
            config_overrides(bad)
    with pytest.raises(ValueError, match="grid"):
        stability_sweep(1, sim_overrides={"grid": 32})


def test_depth_counts_count_completed_actions_by_how_deep_they_went():
    from ffan_jax.data.stability import depth_counts

    zs = [-0.001, -0.004, float("nan"), -0.012, -0.006, 0.0, -0.0031]
    got = depth_counts([{"min_z_during": z} for z in zs])
    assert got["completed"] == 6  # the NaN is an action that did not complete
    assert (got["below_3mm_during"], got["below_5mm_during"], got["below_10mm_during"]) == (
        4,
        2,
        1,
    )
    assert got["deepest_mm"] == [(3, -12.0), (4, -6.0), (1, -4.0), (6, -3.1), (0, -1.0)]


def test_slipped_actions_are_counted_by_kind():
    from ffan_jax.data.stability import slipped_by_kind

    rows = [
        {"kind": "data", "slipped": 0},
        {"kind": "uniform", "slipped": 2},
        {"kind": "uniform", "slipped": 1},
        {"kind": "data", "slipped": 1},
        {"kind": "uniform", "slipped": 0},
    ]
    assert slipped_by_kind(rows) == {"data": 1, "uniform": 2}
    assert slipped_by_kind([{"kind": "data"}]) == {"data": 0, "uniform": 0}  # older rows


def test_a_sweep_action_is_rebuilt_and_replays_as_in_the_sweep():
    """sweep_action(i) gives the state before the sweep's action i and that action (its task's
    earlier actions rerun), so a deep action of a 2,000-action sweep replays in seconds."""
    import numpy as np

    from ffan_jax.data.stability import CHUNK, sweep_action
    from ffan_jax.sim.cloth import ClothConfig, ClothSim

    over = {"vertical_drag": 50.0}
    res = stability_sweep(3, grid=12, seed=3, workers=1, sim_overrides=over)
    state, pick, place, kind, from_step = sweep_action(2, seed=3, grid=12, sim_overrides=over)
    row = res["rows"][2]
    assert (kind, from_step) == (row["kind"], row["from_step"]) == ("data", 2)
    sim = ClothSim(ClothConfig(grid=12, **over))
    sim.set_state(state)
    got = sim.pick_and_place(pick, place)
    assert got.min_z == row["min_z_during"] and sim.positions()[:, 2].min() == row["min_z"]
    sim.close()
    # Another task's action is its own task's: index CHUNK starts flat.
    assert sweep_action(CHUNK, seed=3, grid=12)[4] == 0
    for bad in (-1, 2.0, True):
        with pytest.raises(ValueError, match="index"):
            sweep_action(bad)
    assert np.isfinite(state).all()


@pytest.mark.slow
def test_short_sweep_default_resolution():
    _check(stability_sweep(6, grid=25, workers=1, actions_per_episode=3), 6)
    with pytest.raises(ValueError, match="actions"):
        stability_sweep(0)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="known, with the simulator before the stability settings became the defaults: 2 of "
    "1,000 actions diverge (uniform drags from folded states push the cloth 11.7 and 23.3 mm "
    "through the table while lowering or holding; each is reported as `diverged` and the "
    "state before it restored), and 312 completed actions take a vertex more than 3 mm below "
    "the table at some step. docs/simulator.md, Known limits.",
)
def test_thousand_random_actions_with_the_legacy_simulator():
    from ffan_jax.sim.cloth import LEGACY_OVERRIDES

    res = stability_sweep(1000, grid=25, workers=2, sim_overrides=LEGACY_OVERRIDES)
    _check(res, 1000)
    assert res["below_3mm_during"] == 0, res["deepest_mm"]  # issue 15: never 3 mm under


@pytest.mark.slow
def test_two_thousand_random_actions_at_default_resolution():
    """Issue 15, item 1: 2,000 random actions from another seed than the legacy simulator's
    sweep: no divergence, no invalid state, and no vertex ever more than 3 mm below the table
    (docs/simulator.md, "Stability settings"; the deepest 1.97 mm). About 40 min on 2 cores."""
    res = stability_sweep(2000, grid=25, seed=1, workers=2)
    _check(res, 2000)
    assert res["invalid"] == 0, res["invalid_reasons"]
    assert res["below_3mm_during"] == 0, res["deepest_mm"]


def test_a_sweep_keeps_its_tasks_in_shards_and_resumes_from_them(tmp_path, monkeypatch):
    """With a shard directory each finished task is kept, so a stopped sweep resumes: a rerun
    reads the tasks already there instead of running them, a longer sweep of the same seed
    reuses the shorter one's tasks, a torn shard is rerun, and a directory made for other
    settings is refused naming both hashes."""
    import json
    import os

    from ffan_jax.data import stability
    from ffan_jax.data.stability import CHUNK, stability_sweep

    shards = str(tmp_path / "sweep")
    first = stability_sweep(2, grid=8, seed=5, workers=1, shard_dir=shards)
    assert first["resumed_tasks"] == 0
    assert sorted(os.listdir(shards)) == ["sweep.json", "task-00000-2.json"]
    with open(os.path.join(shards, "sweep.json")) as f:
        key = json.load(f)
    assert key["seed"] == 5 and key["chunk"] == CHUNK and key["simulator"]["grid"] == 8
    ran = []
    real = stability._run_chunk
    monkeypatch.setattr(stability, "_run_chunk", lambda t: ran.append(t) or real(t))
    again = stability_sweep(2, grid=8, seed=5, workers=1, shard_dir=shards)
    assert ran == [] and again["resumed_tasks"] == 1
    assert again["rows"] == first["rows"]  # read back exactly, seconds included
    # A torn shard (a stop while writing cannot leave one, but a disk can) is rerun.
    with open(os.path.join(shards, "task-00000-2.json"), "w") as f:
        f.write('[{"kind"')
    torn = stability_sweep(2, grid=8, seed=5, workers=1, shard_dir=shards)
    assert len(ran) == 1 and torn["resumed_tasks"] == 0
    assert [r["min_z_during"] for r in torn["rows"]] == [r["min_z_during"] for r in first["rows"]]
    # A longer sweep of the same seed reuses the shorter one's whole tasks (tasks of 2 here).
    monkeypatch.setattr(stability, "CHUNK", 2)
    short = str(tmp_path / "short")
    stability_sweep(2, grid=8, seed=5, workers=1, shard_dir=short)
    ran.clear()
    longer = stability_sweep(4, grid=8, seed=5, workers=1, shard_dir=short)
    assert longer["resumed_tasks"] == 1 and len(ran) == 1 and ran[0][1] == 5 * 100_000 + 1

    def untimed(rows):
        return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]

    assert untimed(longer["rows"][:2]) == untimed(first["rows"])  # task 0: the same draw
    monkeypatch.setattr(stability, "CHUNK", CHUNK)
    # Another simulator setting is another sweep.
    with pytest.raises(ValueError, match=r"other settings \(hash \w{12}, this sweep's \w{12}"):
        stability_sweep(2, grid=8, seed=5, shard_dir=shards, sim_overrides={"vertical_drag": 5.0})
    with pytest.raises(ValueError, match="seed"):
        stability_sweep(2, grid=8, seed=6, shard_dir=shards)
    # A torn key is named, and nothing in the directory is touched.
    with open(os.path.join(shards, "sweep.json"), "w") as f:
        f.write('{"seed"')
    with pytest.raises(ValueError, match=r"sweep.json is not a sweep's key"):
        stability_sweep(2, grid=8, seed=5, shard_dir=shards)
    assert os.path.exists(os.path.join(shards, "task-00000-2.json"))
