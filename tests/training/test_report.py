"""The run's report: how a run compares with the scripted controller."""

from __future__ import annotations

import numpy as np
import pytest

from cimorl.training.report import conditioned_utility, scripted_comparison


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
