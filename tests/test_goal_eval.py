"""FlowNet validation on the committed goal sets' pairs (`ffan_jax.train.goal_eval`)."""

import os

import numpy as np
import pytest

from ffan_jax.data.goals import load_goal_set
from ffan_jax.sim.folds import flat_cloth_edges
from ffan_jax.train.goal_eval import goal_pair_metrics, load_goal_pairs

GOALS = os.path.join(os.path.dirname(__file__), "..", "datasets", "goals")


@pytest.fixture(scope="module")
def pairs():
    return load_goal_pairs(GOALS)


def test_multistep_pairs_are_the_folds_of_folded_cloth(pairs):
    ms = load_goal_set(os.path.join(GOALS, "multistep.npz"))
    later = int(sum(n - 1 for n in ms.num_steps))
    assert later >= 1 and pairs.multi_obs.shape == (later, ms.start.shape[1], 3)
    # The first pair is the first goal's second sub-goal, from its first.
    np.testing.assert_array_equal(pairs.multi_obs[0], ms.goals[0, 0])
    np.testing.assert_array_equal(pairs.multi_goal[0], ms.goals[0, 1])
    # Each starts folded: a vertex lies above the top of a flat cloth (2.5 mm).
    assert (pairs.multi_obs[..., 2].max(-1) > 0.005).all()


def test_metrics_are_zero_for_the_exact_flow_and_the_zero_flow_for_none(pairs):
    edges = flat_cloth_edges(pairs.grid)
    exact = goal_pair_metrics(lambda g, o, gl: gl - o, pairs, edges, ransac=False)
    zero = goal_pair_metrics(lambda g, o, gl: 0.0 * o, pairs, edges, ransac=False)
    for name in ("aligned", "aligned_pick", "multistep"):
        assert exact[f"{name}_flow_error_mm"] == pytest.approx(0.0, abs=1e-6)
        assert zero[f"{name}_flow_error_mm"] == pytest.approx(zero[f"{name}_zero_flow_mm"])
    # The committed sets' zero-flow errors (docs/models.md).
    assert zero["aligned_zero_flow_mm"] == pytest.approx(21.68, abs=0.01)
    assert zero["multistep_zero_flow_mm"] == pytest.approx(34.13, abs=0.01)
    # At the scripted picks the flow is the whole action: far above the mean over vertices.
    assert zero["aligned_pick_zero_flow_mm"] == pytest.approx(183.99, abs=0.01)


def test_pick_error_is_taken_at_the_active_pick_vertices_alone():
    from ffan_jax.train.goal_eval import pick_epe_mm

    flow = np.zeros((2, 5, 3))
    pred = np.zeros((2, 5, 3))
    pred[0, 1, 0] = 0.004  # 4 mm off at pair 0's only pick
    pred[0, 3, 0] = 1.0  # a vertex that is no pick: ignored
    pred[1, 2, 1] = 0.002  # pair 1: 2 mm at one pick, 0 at the other
    err = pick_epe_mm(pred, flow, np.array([[1, -1], [2, 4]]))
    np.testing.assert_allclose(err, [4.0, 1.0], atol=1e-9)
