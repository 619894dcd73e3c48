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
