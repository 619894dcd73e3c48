"""The run's report: how a run compares with the scripted controller."""

from __future__ import annotations

import numpy as np
import pytest

from cimorl.training.report import conditioned_utility, scripted_comparison, tchebycheff_favouring


def test_the_scripted_comparison_reads_each_objective_at_the_weight_favouring_it():
    weights = np.array([[0.9, 0.1], [0.2, 0.8], [0.5, 0.5]])
    returns = np.array([[0.6, 0.0], [0.1, 0.3], [0.4, 0.4]])  # [W, K] normalised
    metrics = {"expected_utility_conditioned": 0.2, "expected_utility": 0.25, "hypervolume": 0.1}
    out = scripted_comparison(returns, weights, [0.5, 0.35], 0.1, metrics)
    # objective 0 is favoured by weight 0 (0.6 > 0.5), objective 1 by weight 1 (0.3 < 0.35)
    assert out["at_favouring_weight"] == [0.6, 0.3]
    assert out["objectives_above"] == 1
    # one point: the script's EU is the conditioned utility of that point at every weight
    expected = conditioned_utility(np.tile([0.5, 0.35], (3, 1)), weights, 0.1)
    assert out["scripted_expected_utility"] == pytest.approx(expected)
    assert out["expected_utility_conditioned"] == 0.2 and out["hypervolume"] == 0.1


def test_the_tchebycheff_reading_favours_the_objective_of_smallest_relative_weight():
    weights = np.array([[0.9, 0.1], [0.2, 0.8], [0.5, 0.5]])
    returns = np.array([[0.6, 0.0], [0.1, 0.3], [0.4, 0.4]])
    assert tchebycheff_favouring(weights).tolist() == [1, 0]  # the opposite of the argmax
    metrics = {"expected_utility_conditioned": 0.2, "expected_utility": 0.25, "hypervolume": 0.1}
    out = scripted_comparison(returns, weights, [0.5, 0.35], 0.1, metrics)
    assert out["at_tchebycheff_favouring_weight"] == [0.1, 0.0]
    with pytest.raises(ValueError, match=r"weights \[W, K\]"):
        tchebycheff_favouring(np.ones(3))


def test_the_tchebycheff_favouring_weight_is_where_the_utility_optimum_gives_k_the_most():
    """Brute force: on the front ``sum_i J_i = 1`` the maximiser of ``min_i w_i J_i`` at each
    weight; the weight that gives objective k its largest ``J_k`` is the one named."""
    rng = np.random.default_rng(0)
    k = 3
    weights = rng.dirichlet(np.ones(k), size=12)  # [W, K]
    grid = rng.dirichlet(np.ones(k), size=200_000)  # points of the front, [P, K]
    utility = (weights[:, None, :] * grid[None]).min(-1)  # [W, P], rho = 0
    optimum = grid[utility.argmax(-1)]  # [W, K]: the utility's point at each weight
    np.testing.assert_array_equal(tchebycheff_favouring(weights), optimum.argmax(0))
    assert (tchebycheff_favouring(weights) != weights.argmax(0)).any()


def test_a_loss_logged_on_some_iterations_only_leaves_a_gap_in_its_curve():
    """``loss_imitation`` stops when the guide ends: its curve gets NaN, the plot does not fail."""
    from cimorl.training.report import learning_curves

    history = [
        {"frames": 10, "loss_objective": 1.0, "loss_imitation": 0.5, "return_obj0": 2.0},
        {"frames": 20, "loss_objective": 0.8, "return_obj0": 2.5},
        {"frames": 30, "loss_objective": 0.7, "loss_late": 0.1, "return_obj0": 3.0},
    ]
    curves = learning_curves(history)
    assert list(curves) == ["loss_objective", "loss_imitation", "return_obj0", "loss_late"]
    assert curves["loss_objective"] == [1.0, 0.8, 0.7]
    imitation, late = np.asarray(curves["loss_imitation"]), np.asarray(curves["loss_late"])
    assert imitation[0] == 0.5 and np.isnan(imitation[1:]).all()
    assert np.isnan(late[:2]).all() and late[2] == pytest.approx(0.1)
