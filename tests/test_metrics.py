"""Tests of cimorl.metrics (indicators.py, fronts.py): hypervolume, sparsity, spacing, diversity,
utility, fronts. The hypervolume is checked against an exact inclusion–exclusion written here, not
against another library (pymoo >= 0.6.2 computes it with moocore, which cimorl uses)."""

from __future__ import annotations

import doctest
import itertools
import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import cimorl.metrics
import cimorl.metrics.fronts
import cimorl.metrics.indicators
from cimorl.metrics import (
    cardinality,
    diversity,
    expected_utility,
    front_from_returns,
    front_from_values,
    hypervolume,
    non_dominated_indices,
    normalise,
    normalised_returns,
    pareto_metrics,
    spacing,
    sparsity,
)


@pytest.mark.parametrize(
    "module", [cimorl.metrics, cimorl.metrics.fronts, cimorl.metrics.indicators]
)
def test_doctests(module):
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def _dominated_by_any(p: np.ndarray, points: np.ndarray) -> bool:
    return bool(((points >= p).all(1) & (points > p).any(1)).any())


def _random_front(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """Points near the positive orthant of a sphere, plus dominated interior points."""
    w = rng.dirichlet(np.ones(k), n)
    surface = np.sqrt(w) * 3.0 + rng.normal(scale=0.05, size=(n, k))
    interior = surface[: n // 2] * rng.uniform(0.3, 0.9, size=(n // 2, 1))
    return np.concatenate([surface, interior])


# --------------------------------------------------------------------------- hypervolume
def test_hypervolume_2d_by_hand():
    # staircase (1, 3), (2, 2), (3, 1) above (0, 0): 1*3 + 1*2 + 1*1
    assert hypervolume([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]], [0.0, 0.0]) == pytest.approx(6.0)
    # a reference that is not the origin: (4, 5) and (6, 2) above (1, 1): 3*4 + 2*1
    assert hypervolume([[4.0, 5.0], [6.0, 2.0]], [1.0, 1.0]) == pytest.approx(14.0)
    # mixed signs: one box from (-2, -3) to (1, -1)
    assert hypervolume([[1.0, -1.0]], [-2.0, -3.0]) == pytest.approx(6.0)


def test_hypervolume_3d_by_hand():
    # three unit-thick slabs: 2 + 2 + 2 - 3 pairwise overlaps of 1 + the common unit cube
    pts = [[2.0, 1.0, 1.0], [1.0, 2.0, 1.0], [1.0, 1.0, 2.0]]
    assert hypervolume(pts, [0.0, 0.0, 0.0]) == pytest.approx(4.0)
    # one box [1, 3] x [0, 2] x [-1, 3]
    assert hypervolume([[3.0, 2.0, 3.0]], [1.0, 0.0, -1.0]) == pytest.approx(16.0)
    # a scalar reference is broadcast to all objectives
    assert hypervolume(pts, 0.0) == pytest.approx(4.0)


def test_hypervolume_ignores_points_not_dominating_the_reference_and_empty_sets():
    base = [[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]]
    outside = [[10.0, -1.0], [10.0, 0.0], [-1.0, 10.0]]  # below or on the reference in one dim
    assert hypervolume(base + outside, [0.0, 0.0]) == pytest.approx(6.0)
    assert hypervolume(outside, [0.0, 0.0]) == 0.0
    assert hypervolume(np.zeros((0, 3)), np.zeros(3)) == 0.0


@pytest.mark.parametrize("k", [2, 3, 4])
def test_dominated_points_do_not_change_the_hypervolume(k):
    rng = np.random.default_rng(k)
    front = _random_front(rng, 30, k)
    front = front[non_dominated_indices(front)]
    ref = front.min(0) - 0.5
    scale = rng.uniform(0.1, 0.99, size=(40, 1))
    dominated = front[rng.integers(0, len(front), 40)] * scale + ref * (1 - scale)
    assert all(_dominated_by_any(p, front) for p in dominated)
    hv = hypervolume(front, ref)
    assert hv > 0
    assert hypervolume(np.concatenate([dominated, front]), ref) == pytest.approx(hv, rel=1e-12)


def _exact_hypervolume(points: np.ndarray, ref: np.ndarray) -> float:
    """Inclusion–exclusion over the points that strictly dominate ``ref`` (maximisation):
    ``HV = sum_{S != {}} (-1)^(|S| + 1) prod_k (min_{p in S} p_k - ref_k)``; ``2^P - 1`` terms."""
    inside = [p for p in np.asarray(points, dtype=np.float64) if (p > ref).all()]
    total = 0.0
    for size in range(1, len(inside) + 1):
        for subset in itertools.combinations(inside, size):
            corner = np.min(subset, axis=0)  # the intersection of the boxes [ref, p], p in S
            total += (-1) ** (size + 1) * float(np.prod(corner - ref))
    return total


def test_exact_hypervolume_helper_by_hand():
    assert _exact_hypervolume(np.array([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]]), np.zeros(2)) == 6.0
    assert _exact_hypervolume(np.zeros((0, 2)), np.zeros(2)) == 0.0


@pytest.mark.parametrize("k", [2, 3, 4])
def test_hypervolume_matches_inclusion_exclusion_on_random_fronts(k):
    rng = np.random.default_rng(k)
    for n in range(1, 8):
        for _ in range(5):
            points = rng.normal(size=(n, k)) * rng.uniform(0.5, 3.0, size=k)  # mixed signs
            for ref in (points.min(0) - rng.uniform(0.0, 0.5, size=k), np.median(points, 0)):
                expected = _exact_hypervolume(points, ref)  # median: some points outside
                assert hypervolume(points, ref) == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # torch tensors go in as well (float32 points are converted to float64 first)
    points = torch.rand(6, k, generator=torch.Generator().manual_seed(k))
    ref = torch.zeros(k, dtype=torch.float64)
    exact = _exact_hypervolume(points.double().numpy(), ref.numpy())
    assert hypervolume(points, ref) == pytest.approx(exact, rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    k=st.integers(2, 4),
    data=st.data(),
)
def test_hypervolume_matches_inclusion_exclusion_on_grid_fronts(k, data):
    """Coordinates on a half-integer grid: duplicates, dominated points, ties and points on the
    reference boundary (``p_k == ref_k``) come up often."""
    n = data.draw(st.integers(1, 7), label="n")
    grid = st.integers(-4, 4).map(lambda v: v / 2)
    points = np.array(
        data.draw(
            st.lists(st.lists(grid, min_size=k, max_size=k), min_size=n, max_size=n), label="points"
        )
    )
    ref = np.array(data.draw(st.lists(grid, min_size=k, max_size=k), label="ref"))
    expected = _exact_hypervolume(points, ref)
    assert hypervolume(points, ref) == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_hypervolume_degenerate_fronts():
    ref = np.zeros(3)
    front = np.array([[2.0, 1.0, 1.0], [1.0, 2.0, 1.0], [1.0, 1.0, 2.0]])
    hv = hypervolume(front, ref)
    assert hv == pytest.approx(_exact_hypervolume(front, ref)) == pytest.approx(4.0)
    # duplicates count once
    assert hypervolume(np.concatenate([front, front, front[:1]]), ref) == pytest.approx(hv)
    # dominated points add nothing (one of them equal to a front point in two objectives)
    dominated = np.array([[1.0, 1.0, 1.0], [2.0, 0.5, 1.0], [0.5, 0.5, 0.5]])
    assert hypervolume(np.concatenate([dominated, front]), ref) == pytest.approx(hv)
    # a point on the reference boundary (p_k == ref_k in one objective) has no volume
    boundary = np.array([[5.0, 0.0, 5.0], [0.0, 0.0, 0.0]])
    assert hypervolume(boundary, ref) == 0.0 == _exact_hypervolume(boundary, ref)
    assert hypervolume(np.concatenate([front, boundary]), ref) == pytest.approx(hv)
    # one point: the volume of its box
    assert hypervolume([[1.5, 2.0, 3.0]], ref) == pytest.approx(9.0)


def test_hypervolume_of_an_empty_front_is_zero_when_k_is_known():
    assert hypervolume(np.zeros((0, 2)), [0.0, 0.0]) == 0.0
    assert hypervolume(np.zeros(0), [0.0, 0.0, 0.0]) == 0.0  # shape (0,): K from the reference
    assert hypervolume([], np.zeros(4)) == 0.0
    assert hypervolume(torch.zeros(0), torch.zeros(2)) == 0.0
    assert hypervolume(np.zeros((0, 2)), 0.0) == 0.0  # a scalar reference: K from the points
    with pytest.raises(ValueError, match=r"needs ref_point of shape \[K\]"):
        hypervolume([], 0.0)  # neither tells K
    with pytest.raises(ValueError, match=r"ref_point must have shape \[K=2\]"):
        hypervolume(np.zeros((0, 2)), [0.0, 0.0, 0.0])


def test_hypervolume_bad_shapes_and_values():
    with pytest.raises(ValueError, match=r"points must have shape \[P, K\].*\(3,\)"):
        hypervolume([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"ref_point must have shape \[K=2\].*\(3,\)"):
        hypervolume([[1.0, 2.0]], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="points must be finite"):
        hypervolume([[1.0, float("nan")]], [0.0, 0.0])


# --------------------------------------------------------------------------- distribution
def test_sparsity_by_hand():
    # objective 1 sorted 0, 1, 3: gaps 1, 2; objective 2 sorted 0, 2, 4: gaps 2, 2
    front = np.array([[0.0, 4.0], [1.0, 2.0], [3.0, 0.0]])
    assert sparsity(front) == pytest.approx((1 + 4 + 4 + 4) / 2)
    assert sparsity(front[[2, 0, 1]]) == pytest.approx(6.5)  # order does not matter
    # 3-D: gaps (1, 1), (1, 2), (0, 5) -> (2 + 5 + 25) / 2
    assert sparsity([[0.0, 0.0, 5.0], [1.0, 1.0, 0.0], [2.0, 3.0, 0.0]]) == pytest.approx(16.0)
    assert sparsity([[1.0, 2.0]]) == 0.0
    assert sparsity(np.zeros((0, 2))) == 0.0


def test_spacing_by_hand_uses_manhattan_nearest_neighbours():
    # L1 nearest-neighbour distances (2, 2, 4), mean 8/3: sqrt(((2/3)^2 * 2 + (4/3)^2) / 2)
    front = [[0.0, 3.0], [1.0, 2.0], [3.0, 0.0]]
    assert spacing(front) == pytest.approx(math.sqrt(4 / 3))
    # (Euclidean nearest-neighbour distances would give sqrt(2/3))
    assert spacing(front) != pytest.approx(math.sqrt(2 / 3))
    assert spacing([[0.0, 2.0], [1.0, 1.0], [2.0, 0.0]]) == pytest.approx(0.0)  # evenly spaced
    # 4 points, d = (1, 1, 3, 3): mean 2, sqrt(4 / 3)
    assert spacing([[0.0, 8.0], [1.0, 8.0], [5.0, 1.0], [5.0, -2.0]]) == pytest.approx(
        math.sqrt(4 / 3)
    )
    assert spacing([[1.0, 2.0]]) == 0.0


def test_diversity_by_hand_is_the_mean_pairwise_distance():
    assert diversity([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]]) == pytest.approx(20 / 3)
    assert diversity([[0.0, 1.0], [1.0, 0.0]]) == pytest.approx(math.sqrt(2))
    # 3-D: distances 3 (a-b), 4 (a-c), 5 (b-c)
    assert diversity([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 4.0, 0.0]]) == pytest.approx(4.0)
    assert diversity([[1.0, 2.0]]) == 0.0


def test_cardinality_counts_distinct_non_dominated_points():
    pts = [[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.5, 0.5], [0.4, 0.4], [0.0, 0.0]]
    assert cardinality(pts) == 3
    assert non_dominated_indices(pts).tolist() == [0, 1, 3]
    assert cardinality(np.zeros((0, 2))) == 0


# --------------------------------------------------------------------------- expected utility
FRONT = [[1.0, 0.0], [0.4, 0.4]]
WEIGHTS = [[0.5, 0.5], [0.8, 0.2]]


def test_expected_utility_tchebycheff_by_hand():
    # w=(.5,.5): U(1,0)=0+.01, U(.4,.4)=.2+.008; w=(.8,.2): U(1,0)=.01, U(.4,.4)=.08+.008
    assert expected_utility(FRONT, WEIGHTS) == pytest.approx((0.208 + 0.088) / 2)
    assert expected_utility(FRONT, WEIGHTS, rho=0.0) == pytest.approx((0.2 + 0.08) / 2)
    # a reference shifts the returns: J - (-1, -1) = (2, 1), (1.4, 1.4), rho = 0
    # w=(.5,.5): max(.5, .7); w=(.8,.2): max(.2, .28)
    assert expected_utility(FRONT, WEIGHTS, rho=0.0, reference=[-1.0, -1.0]) == pytest.approx(
        (0.7 + 0.28) / 2
    )


def test_expected_utility_linear_by_hand():
    # w=(.5,.5): max(.5, .4); w=(.8,.2): max(.8, .4)
    assert expected_utility(FRONT, WEIGHTS, utility="linear") == pytest.approx(0.65)
    # shifted by (-1, -1): max(1.5, 1.4), max(1.8, 1.4)
    assert expected_utility(
        FRONT, WEIGHTS, utility="linear", reference=[-1.0, -1.0]
    ) == pytest.approx(1.65)


def test_expected_utility_is_the_mean_of_the_best_point_per_weight_on_random_fronts():
    rng = np.random.default_rng(0)
    front, w = rng.random((7, 3)), rng.dirichlet(np.ones(3), 11)
    best = [max(min(wi * j) + 0.05 * sum(j) for j in front) for wi in w]
    assert expected_utility(front, torch.from_numpy(w), rho=0.05) == pytest.approx(np.mean(best))


def test_expected_utility_errors():
    with pytest.raises(ValueError, match="utility must be"):
        expected_utility(FRONT, WEIGHTS, utility="chebyshev")
    with pytest.raises(ValueError, match=r"weights must have K=2"):
        expected_utility(FRONT, [[0.2, 0.3, 0.5]])
    with pytest.raises(ValueError, match="at least one point"):
        expected_utility(np.zeros((0, 2)), WEIGHTS)
    with pytest.raises(ValueError, match="rho must be >= 0"):
        expected_utility(FRONT, WEIGHTS, rho=-1.0)


# --------------------------------------------------------------------------- normalisation
def test_normalise_and_its_errors():
    out = normalise([[0.0, 10.0], [5.0, 20.0], [15.0, 0.0]], [0.0, 10.0], [10.0, 20.0])
    np.testing.assert_allclose(out, [[0.0, 0.0], [0.5, 1.0], [1.5, -1.0]])  # not clipped
    with pytest.raises(ValueError, match="high > low"):
        normalise([[0.0, 1.0]], [0.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"low must have shape \[K=2\]"):
        normalise([[0.0, 1.0]], [0.0, 1.0, 2.0], [1.0, 2.0])


def test_normalised_returns_shift_and_scale_over_all_methods():
    out = normalised_returns(
        {"a": [[0.0, 10.0, 3.0], [2.0, 30.0, 3.0]], "b": torch.tensor([4.0, 20.0, 3.0])}
    )
    np.testing.assert_allclose(out["a"], [[0.0, 0.0, 1.0], [0.5, 1.0, 1.0]])
    np.testing.assert_allclose(out["b"], [[1.0, 0.5, 1.0]])  # a [K] array is one seed
    with pytest.raises(ValueError, match=r"returns_by_method\['b'\] must have K=2"):
        normalised_returns({"a": [[0.0, 1.0]], "b": [[0.0, 1.0, 2.0]]})
    with pytest.raises(ValueError, match="at least one method"):
        normalised_returns({})


# --------------------------------------------------------------------------- pareto_metrics
def test_pareto_metrics_drops_dominated_points_and_records_settings():
    pts = [[1.0, 3.0], [2.0, 2.0], [3.0, 1.0], [1.0, 1.0], [2.0, 2.0]]
    m = pareto_metrics(pts, WEIGHTS, [0.0, 0.0])
    front = [[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]]
    assert m["front"] == front
    assert m["cardinality"] == 3 and m["num_points"] == 5
    assert m["hypervolume"] == pytest.approx(6.0)
    assert m["sparsity"] == pytest.approx(sparsity(front))
    assert m["spacing"] == pytest.approx(spacing(front))
    assert m["diversity"] == pytest.approx(diversity(front))
    assert m["expected_utility"] == pytest.approx(expected_utility(front, WEIGHTS))
    assert m["ref_point"] == [0.0, 0.0] and m["normalisation"] is None
    assert m["utility"] == "tchebycheff" and m["rho"] == 0.01 and m["utility_reference"] is None
    json.dumps(m)  # the results file can hold it as it is


def test_pareto_metrics_normalises_first_and_records_the_bounds():
    pts = [[2.0, 30.0], [4.0, 20.0]]
    # normalised by (0, 10)-(4, 30): (0.5, 1), (1, 0.5); HV above 0 = 0.5 * 1 + 0.5 * 0.5
    for normalisation in (([0.0, 10.0], [4.0, 30.0]), {"low": [0.0, 10.0], "high": [4.0, 30.0]}):
        m = pareto_metrics(pts, [[0.5, 0.5]], 0.0, normalisation, utility="linear")
        assert m["hypervolume"] == pytest.approx(0.75)
        assert m["expected_utility"] == pytest.approx(0.75)
        assert m["front"] == [[0.5, 1.0], [1.0, 0.5]]
        assert m["normalisation"] == {"low": [0.0, 10.0], "high": [4.0, 30.0]}
        assert m["ref_point"] == [0.0, 0.0] and m["utility"] == "linear"
    with pytest.raises(ValueError, match="normalisation must be"):
        pareto_metrics(pts, [[0.5, 0.5]], 0.0, {"lo": [0.0, 0.0], "high": [1.0, 1.0]})
    with pytest.raises(ValueError, match="normalisation must be"):
        pareto_metrics(pts, [[0.5, 0.5]], 0.0, ([0.0, 0.0],))


# --------------------------------------------------------------------------- front approximation
def _quarter_circle(n: int) -> np.ndarray:
    t = np.linspace(0.0, np.pi / 2, n)
    return np.stack([np.cos(t), np.sin(t)], axis=1)


def test_front_from_values_prunes_to_non_dominated_representatives_deterministically():
    rng = np.random.default_rng(0)
    values = np.concatenate([_quarter_circle(120), rng.random((80, 2)) * 0.6])  # + dominated
    values = values[rng.permutation(len(values))]
    front, index = front_from_values(values, n_clusters=10, seed=3, return_index=True)
    assert 1 <= len(front) <= 10
    np.testing.assert_array_equal(front, values[index])  # rows of the input, in its order
    assert (np.diff(index) > 0).all()
    assert not any(_dominated_by_any(p, values) for p in front)  # non-dominated in the input
    again = front_from_values(values, n_clusters=10, seed=3)
    np.testing.assert_array_equal(front, again)


def test_front_from_values_picks_one_point_per_cluster():
    # three tight groups along the line x + y = 10, all non-dominated
    offsets = np.linspace(-0.05, 0.05, 7)
    groups = [np.stack([c + offsets, 10.0 - c - offsets], 1) for c in (1.0, 5.0, 9.0)]
    values = np.concatenate(groups)
    _, index = front_from_values(values, n_clusters=3, seed=0, return_index=True)
    assert sorted(set(index // 7)) == [0, 1, 2]  # one representative from each group
    # the representative is the point nearest the centroid: the middle point of each group
    assert index.tolist() == [3, 10, 17]


def test_front_from_values_counts_noise_as_one_point_at_its_resolution():
    """A critic that barely moves with the weight: 1e-6 apart is one point, not n_clusters."""
    rng = np.random.default_rng(0)
    base = np.array([0.3, -0.2, 0.9])
    t = rng.random((200, 1))
    values = base + 1e-6 * np.concatenate([t, 1 - t, rng.random((200, 1))], 1)  # a tiny front
    assert len(front_from_values(values, n_clusters=20)) == 20  # noise read as a wide front
    assert len(front_from_values(values, n_clusters=20, resolution=0.01)) == 1
    # a real front is kept: 1 % cells on a unit quarter circle leave every cluster its point
    circle = _quarter_circle(200)
    assert len(front_from_values(circle, n_clusters=10, resolution=[0.01, 0.01])) == 10
    with pytest.raises(ValueError, match="resolution must be finite and >= 0"):
        front_from_values(circle, n_clusters=10, resolution=-1.0)


def test_front_from_values_keeps_small_fronts_and_scales_objectives():
    values = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.1, 0.1], [0.5, 0.5]])
    # fewer distinct non-dominated points than clusters: all of them, one copy each
    np.testing.assert_array_equal(front_from_values(values, 5), values[[0, 1, 2]])
    # objective 2 spans 1000x objective 1: without scaling k-means sees only objective 2
    arc = _quarter_circle(60) * np.array([1.0, 1000.0])
    scaled = front_from_values(arc, 4, seed=0)
    raw = front_from_values(arc, 4, seed=0, scale=False)
    assert len(scaled) == len(raw) == 4
    assert scaled[:, 0].min() < 0.3 and raw[:, 0].min() > scaled[:, 0].min()
    with pytest.raises(ValueError, match="n_clusters must be >= 1"):
        front_from_values(values, 0)
    with pytest.raises(ValueError, match=r"values must have shape \[P, K\]"):
        front_from_values(values[None], 3)


def test_front_from_returns_filters_and_averages_episodes():
    returns = [[1.0, 0.0], [0.4, 0.4], [0.2, 0.3], [0.0, 1.0]]
    front, index = front_from_returns(returns, return_index=True)
    assert front.tolist() == [[1.0, 0.0], [0.4, 0.4], [0.0, 1.0]] and index.tolist() == [0, 1, 3]
    per_episode = torch.tensor([[[0.0, 1.0], [2.0, 1.0]], [[0.5, 0.5], [0.5, 0.5]]])  # [W, E, K]
    assert front_from_returns(per_episode).tolist() == [[1.0, 1.0]]
    with pytest.raises(ValueError, match=r"returns must have shape \[W, K\] or \[W, E, K\]"):
        front_from_returns([1.0, 2.0])


def test_reference_point_lies_below_every_point_and_keeps_extremes_in_volume():
    from cimorl.metrics import hypervolume, reference_point

    pts = np.array([[0.0, 2.0], [1.0, 1.0], [2.0, -1.0]])
    ref = reference_point(pts)
    assert (pts > ref).all()
    np.testing.assert_allclose(ref, [-0.201, -1.301])
    assert hypervolume(pts[:1], ref) > 0  # a point at an objective's minimum still counts
    with pytest.raises(ValueError, match=r"\[P, K\]"):
        reference_point(np.zeros((0, 2)))
