"""Pareto-front metrics and Pareto-front approximation (CIMORL paper Sec. VII).

* :mod:`cimorl.metrics.indicators`: :func:`hypervolume`, :func:`sparsity`, :func:`spacing`,
  :func:`diversity`, :func:`cardinality`, :func:`expected_utility` and :func:`pareto_metrics`
  (all of them on one front, with the settings used);
* :mod:`cimorl.metrics.fronts`: :func:`non_dominated_indices`, :func:`normalise`,
  :func:`normalised_returns`, :func:`reference_point`, and the two front approximations
  :func:`front_from_values` (critic over ``w*``, pruned by k-means) and
  :func:`front_from_returns` (evaluation rollouts).

Conventions (all functions):

* **Maximisation.** Returns and values are **maximised**: a point ``a`` dominates ``b`` iff
  ``a >= b`` in every objective and ``a > b`` in one (the paper's Definition, the same test as
  :func:`cimorl.objectives.pareto.non_dominated`). The hypervolume is measured from a reference
  point that the front should dominate (a lower bound, a nadir). Only moocore, which minimises,
  sees negated points.
* **Inputs** are numpy arrays, torch tensors (detached, moved to the CPU) or nested lists of
  objective vectors ``[P, K]``; the last dim is the objective dim ``K``. They are converted to
  ``float64``; a wrong shape or a non-finite entry raises a ``ValueError`` that names the
  argument and its shape.
* **Outputs** are plain Python ``float``/``int`` values or numpy ``float64`` arrays.

The distribution metrics (:func:`sparsity`, :func:`spacing`, :func:`diversity`) take the set they
are given as it is; :func:`pareto_metrics` first keeps the non-dominated points (one copy of
equal points), which is the set the paper measures. See ``docs/metrics.md`` for the definitions
and for the direction of each metric.

Examples:
    >>> from cimorl.metrics import hypervolume, pareto_metrics
    >>> hypervolume([[1.0, 3.0], [3.0, 1.0]], ref_point=0.0)
    5.0
"""

from __future__ import annotations

from cimorl.metrics.fronts import (
    front_from_returns,
    front_from_values,
    non_dominated_indices,
    normalise,
    normalised_returns,
    reference_point,
)
from cimorl.metrics.indicators import (
    cardinality,
    diversity,
    expected_utility,
    hypervolume,
    pareto_metrics,
    spacing,
    sparsity,
)

__all__ = [
    "cardinality",
    "diversity",
    "expected_utility",
    "front_from_returns",
    "front_from_values",
    "hypervolume",
    "non_dominated_indices",
    "normalise",
    "normalised_returns",
    "pareto_metrics",
    "reference_point",
    "spacing",
    "sparsity",
]
