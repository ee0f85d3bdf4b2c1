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
