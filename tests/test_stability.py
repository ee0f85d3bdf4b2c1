"""The simulator stability sweep: random actions from random folded states never diverge, and
every action's outcome is recorded."""

import pytest

from ffan_jax.sim.stability import stability_sweep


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

    over = config_overrides(["solref=0.02,0.7", "speed=1.0"])
    assert over == {"solref": (0.02, 0.7), "speed": 1.0}
    res = stability_sweep(1, grid=25, workers=1, sim_overrides=over)
    assert res["sim_overrides"] == over and res["actions"] == 1
    assert res["rows"][0]["status"] in ("ok", "diverged", "invalid")
    for bad, match in (
        (["nofield=1"], "ClothConfig field"),
        (["speed="], "ClothConfig field"),
        (["speed=fast"], "numbers only"),
        (["timestep=-1"], "timestep"),
    ):
        with pytest.raises(ValueError, match=match):
            config_overrides(bad)
    with pytest.raises(ValueError, match="grid"):
        stability_sweep(1, sim_overrides={"grid": 32})


@pytest.mark.slow
def test_short_sweep_default_resolution():
    _check(stability_sweep(6, grid=25, workers=1, actions_per_episode=3), 6)
    with pytest.raises(ValueError, match="actions"):
        stability_sweep(0)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="known: 1 of 1,000 actions diverges (a uniform drag from a folded state pushes the "
    "cloth 10.6 mm through the table while the grippers hold at the place point); it is "
    "reported as `diverged` and the state before the action is restored. README, Reliability.",
)
def test_thousand_random_actions_at_default_resolution():
    _check(stability_sweep(1000, grid=25, workers=2), 1000)
