"""Tests of cimorl.objectives.scalarisation (paper Eq. (3), Eq. (4), Sec. IV-B)."""

from __future__ import annotations

import doctest
import importlib.util
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import cimorl.objectives.scalarisation as scal
from cimorl.objectives import (
    deviation_scale,
    linear_scalarisation,
    non_dominated,
    normalised_deviation,
    objective_deviation,
    tchebycheff_scalarisation,
    uniform_simplex,
    worst_objective,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "tchebycheff_front.py"
HYP = settings(max_examples=40, deadline=None)


def _load_example():
    spec = importlib.util.spec_from_file_location("tchebycheff_front_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def example():
    return _load_example()


def test_doctests():
    result = doctest.testmod(scal, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


# --------------------------------------------------------------------------- reference formulas
def _reference_team_tchebycheff(w, J, rho):
    """Eq. (4) with explicit loops: [N, K] -> scalar."""
    n, k = J.shape
    per_objective = [sum(w[j, i] * J[j, i] for j in range(n)) for i in range(k)]
    return min(per_objective) + rho * sum(J[j, i] for j in range(n) for i in range(k))


def _reference_deviation(w, V, v_star, eps, reduction):
    """Sec. IV-B with explicit loops: [N, K] -> scalar."""
    n, k = V.shape
    d = [
        [w[j, i] * abs(V[j, i] - v_star[i]) / (abs(v_star[i]) + eps) for i in range(k)]
        for j in range(n)
    ]
    if reduction == "sum_max":
        return sum(max(row) for row in d)
    return max(sum(d[j][i] for j in range(n)) for i in range(k))


def test_tchebycheff_matches_equations():
    g = torch.Generator().manual_seed(0)
    w = uniform_simplex(12, 3, g, dtype=torch.float64).reshape(4, 3, 3)  # [B=4, N=3, K=3]
    J = torch.randn(4, 3, 3, generator=g, dtype=torch.float64)
    team = tchebycheff_scalarisation(w, J, rho=0.05, agents=True)
    assert team.shape == (4,)
    for b in range(4):
        assert team[b].item() == pytest.approx(_reference_team_tchebycheff(w[b], J[b], 0.05))
    # without agents: Eq. (3) on every row
    single = tchebycheff_scalarisation(w, J, rho=0.05)
    assert single.shape == (4, 3)
    expected = (w * J).amin(-1) + 0.05 * J.sum(-1)
    torch.testing.assert_close(single, expected)
    # one agent: the team form is the single form
    torch.testing.assert_close(
        tchebycheff_scalarisation(w[:, :1], J[:, :1], agents=True),
        tchebycheff_scalarisation(w[:, 0], J[:, 0]),
    )


def test_tchebycheff_reference_point_and_broadcast():
    w = torch.tensor([0.5, 0.5])  # [K] broadcasts against [P, K]
    J = torch.tensor([[-1.0, 2.0], [0.0, 0.0]])
    z = torch.tensor([-2.0, -1.0])
    out = tchebycheff_scalarisation(w, J, rho=0.0, reference=z)
    torch.testing.assert_close(out, torch.tensor([0.5, 0.5]))
    assert tchebycheff_scalarisation(w, torch.zeros(5, 6, 2)).shape == (5, 6)


def test_linear_scalarisation():
    w = torch.tensor([[0.2, 0.8], [0.5, 0.5]])  # [N=2, K=2]
    J = torch.tensor([[1.0, 2.0], [3.0, -1.0]])
    torch.testing.assert_close(linear_scalarisation(w, J), torch.tensor([1.8, 1.0]))
    torch.testing.assert_close(linear_scalarisation(w, J, agents=True), torch.tensor(2.8))
    assert linear_scalarisation(w.expand(7, 2, 2), J, agents=True).shape == (7,)


@pytest.mark.parametrize("reduction", ["sum_max", "max_sum"])
def test_normalised_deviation_matches_paper(reduction):
    g = torch.Generator().manual_seed(1)
    w = uniform_simplex(15, 4, g, dtype=torch.float64).reshape(5, 3, 4)  # [B=5, N=3, K=4]
    V = torch.randn(5, 3, 4, generator=g, dtype=torch.float64)
    v_star = torch.tensor([1.0, -2.0, 0.5, 0.0], dtype=torch.float64)  # mixed signs, and 0
    out = normalised_deviation(
        w, V, v_star, normalisation="paper", agents=True, reduction=reduction
    )
    assert out.shape == (5,)
    assert (out >= 0).all()
    for b in range(5):
        ref = _reference_deviation(w[b], V[b], v_star, 1e-6, reduction)
        assert out[b].item() == pytest.approx(ref.item(), rel=1e-12)


def test_normalised_deviation_per_batch_utopia_and_single_vectors():
    g = torch.Generator().manual_seed(2)
    w = uniform_simplex(6, 2, g).reshape(3, 2, 2)  # [B=3, N=2, K=2]
    V = torch.rand(3, 2, 2, generator=g)
    v_star = torch.rand(3, 2, generator=g) + 1.0  # one utopia per batch element: [B, K]
    nadir = torch.zeros(3, 2)
    out = normalised_deviation(w, V, v_star, nadir=nadir, agents=True)
    for b in range(3):
        torch.testing.assert_close(
            out[b], normalised_deviation(w[b], V[b], v_star[b], nadir=nadir[b], agents=True)
        )
    # agents=False: one L per row, max_i w_i d_i
    rows = normalised_deviation(w, V, v_star[:, None, :], nadir=nadir[:, None, :])
    assert rows.shape == (3, 2)
    torch.testing.assert_close(rows.sum(-1), out)  # sum_max = sum over agents of the rows
    # zero at the utopia
    at_utopia = v_star[:, None].expand(3, 2, 2)
    assert normalised_deviation(w, at_utopia, v_star, nadir=nadir, agents=True).abs().max() == 0


def test_worst_objective():
    g = torch.Generator().manual_seed(3)
    w = uniform_simplex(8 * 3, 3, g).reshape(8, 3, 3)
    V = torch.randn(8, 3, 3, generator=g)
    v_star, nadir = V.amax((0, 1)), V.amin((0, 1))
    for normalisation, terms in (
        ("paper", (w * (V - v_star).abs() / (v_star.abs() + 1e-6)).sum(-2)),  # [B, K]
        ("range", (w * (v_star - V) / (v_star - nadir + 1e-6)).sum(-2)),
    ):
        kw = {"nadir": nadir, "normalisation": normalisation}
        j = worst_objective(w, V, v_star, **kw)
        assert j.shape == (8,) and j.dtype == torch.long
        torch.testing.assert_close(terms.gather(-1, j[:, None]).squeeze(-1), terms.amax(-1))
        # the worst objective reaches the team (max_sum) deviation
        torch.testing.assert_close(
            terms.amax(-1),
            normalised_deviation(w, V, v_star, agents=True, reduction="max_sum", **kw),
        )
        assert worst_objective(w[:, 0], V[:, 0], v_star, agents=False, **kw).shape == (8,)


def test_range_deviation_is_scale_and_shift_free_and_agrees_with_the_paper_at_nadir_zero():
    """Per objective, ``(v* - V)_+ / (v* - z)``: the unit and the origin of a return do not matter.

    The printed ``|V - v*| / |v*|`` changes with the origin (a collision utopia of ~0 blew it
    up); with the nadir at 0 and values below a positive utopia both forms agree.
    """
    g = torch.Generator().manual_seed(4)
    V = torch.rand(50, 3, generator=g, dtype=torch.float64) * 10  # [P, K]
    v_star, nadir = V.amax(0), V.amin(0)
    d = objective_deviation(V, v_star, nadir, eps=0.0)
    assert ((d >= 0) & (d <= 1)).all()
    a, b = torch.tensor([3.0, 0.01, 200.0], dtype=torch.float64), torch.tensor([-5.0, 7.0, -1e3])
    moved = objective_deviation(V * a + b, v_star * a + b, nadir * a + b, eps=0.0)
    torch.testing.assert_close(moved, d)  # affine per objective: unchanged
    paper_moved = objective_deviation(V + b, v_star + b, normalisation="paper", eps=0.0)
    assert not torch.allclose(paper_moved, objective_deviation(V, v_star, normalisation="paper"))
    torch.testing.assert_close(
        objective_deviation(V, v_star, torch.zeros(3, dtype=torch.float64)),
        objective_deviation(V, v_star, normalisation="paper"),
    )
    assert deviation_scale(v_star, nadir, eps=0.0).equal(v_star - nadir)
    with pytest.raises(ValueError, match="needs the nadir"):
        objective_deviation(V, v_star)


@pytest.mark.parametrize(
    ("fn", "kwargs"),
    [
        (tchebycheff_scalarisation, {}),
        (linear_scalarisation, {}),
        (normalised_deviation, {"utopia": torch.ones(3)}),
        (worst_objective, {"utopia": torch.ones(3), "agents": False}),
    ],
)
def test_mismatched_objective_dims_raise(fn, kwargs):
    with pytest.raises(ValueError, match=r"\(4, 2\).*\(4, 3\)"):
        fn(torch.full((4, 2), 0.5), torch.ones(4, 3), **kwargs)


def test_bad_shapes_and_arguments_raise():
    w, J = torch.full((4, 3), 1 / 3), torch.ones(4, 3)
    with pytest.raises(ValueError, match="do not broadcast"):
        tchebycheff_scalarisation(torch.full((5, 3), 1 / 3), J)
    with pytest.raises(ValueError, match=r"agents=True.*\(3,\)"):
        tchebycheff_scalarisation(w[0], J[0], agents=True)
    with pytest.raises(ValueError, match="rho"):
        tchebycheff_scalarisation(w, J, rho=-0.1)
    with pytest.raises(ValueError, match=r"utopia.*\(2,\)"):
        normalised_deviation(w, J, torch.ones(2))
    with pytest.raises(ValueError, match="utopia of shape"):
        normalised_deviation(w, J, torch.ones(5, 3))
    with pytest.raises(ValueError, match="reduction"):
        normalised_deviation(w, J, torch.ones(3), reduction="mean")
    with pytest.raises(ValueError, match=r"reference.*\(2,\)"):
        tchebycheff_scalarisation(w, J, reference=torch.zeros(2))


# --------------------------------------------------------------------------- the dented front
def test_dent_is_reached_by_tchebycheff_but_never_by_linear(example):
    front = example.toy_front()  # [P, 2], all non-dominated
    dent = example.dent_mask(front)
    assert 0 < int(dent.sum()) < front.shape[0]
    # linear: no weight of a dense grid (ends included) ever selects a dent point
    t = torch.linspace(0, 1, 10001, dtype=torch.float64)
    weights = torch.stack([t, 1 - t], -1)  # [W, 2]
    linear_pick = linear_scalarisation(weights[:, None], front[None]).argmax(-1)
    assert not dent[linear_pick].any()
    # and by the chord argument of dent_mask it cannot for any weight: every dent point is
    # strictly beaten by some front point for every weight of the grid
    best = linear_scalarisation(weights[:, None], front[None]).amax(-1)  # [W]
    dent_scores = linear_scalarisation(weights[:, None], front[dent][None])  # [W, D]
    assert (dent_scores < best[:, None]).all()
    # Tchebycheff: some weights select dent points
    tcheb_pick = tchebycheff_scalarisation(weights[::100, None], front[None]).argmax(-1)
    assert dent[tcheb_pick].any()


def test_tchebycheff_reaches_every_front_point(example):
    """Pareto completeness (rho = 0): w proportional to 1 / J selects J."""
    front = example.toy_front()
    interior = front[(front > 1e-3).all(-1)]  # [P', 2]
    w = 1.0 / interior
    w = w / w.sum(-1, keepdim=True)
    u = tchebycheff_scalarisation(w[:, None], interior[None], rho=0.0)  # [P', P']
    torch.testing.assert_close(u.diagonal(), u.amax(-1), rtol=0, atol=1e-12)


def test_example_main_writes_the_figure(example, tmp_path):
    out = tmp_path / "front.png"
    result = example.main(out)
    assert out.is_file() and out.stat().st_size > 0
    assert result["weights"].shape == (20, 2)
    assert result["dent"][result["tchebycheff"]].any()
    assert not result["dent"][result["linear"]].any()


# --------------------------------------------------------------------------- weak dominance
def test_plain_tchebycheff_ties_on_a_weakly_dominated_point():
    a, b = torch.tensor([1.0, 1.0]), torch.tensor([1.0, 0.5])  # a dominates b, b weakly optimal
    w = torch.tensor([0.2, 0.8])  # min_i w_i J_i = 0.2 for both
    assert tchebycheff_scalarisation(w, a, rho=0.0) == tchebycheff_scalarisation(w, b, rho=0.0)
    assert tchebycheff_scalarisation(w, a) > tchebycheff_scalarisation(w, b)


_coords = st.floats(-10, 10, allow_nan=False, width=64)


@HYP
@given(
    a=st.lists(_coords, min_size=3, max_size=3),
    delta=st.lists(st.sampled_from([0.0, 0.5, 1e-3, 2.0]), min_size=3, max_size=3),
    w=st.lists(st.sampled_from([0.0, 0.1, 0.3, 1.0]), min_size=3, max_size=3),
    rho=st.sampled_from([0.01, 0.1]),
)
def test_augmented_tchebycheff_strictly_prefers_the_dominating_point(a, delta, w, rho):
    if sum(delta) == 0 or sum(w) == 0:
        return  # b must be dominated, w must be a weight
    a_t = torch.tensor(a, dtype=torch.float64)
    b_t = a_t - torch.tensor(delta, dtype=torch.float64)  # a dominates b
    w_t = torch.tensor(w, dtype=torch.float64)
    w_t = w_t / w_t.sum()
    assert tchebycheff_scalarisation(w_t, a_t, rho=rho) > tchebycheff_scalarisation(
        w_t, b_t, rho=rho
    )


@HYP
@given(seed=st.integers(0, 2**16), n=st.integers(2, 12), k=st.integers(2, 4))
def test_augmented_tchebycheff_never_selects_a_dominated_point(seed, n, k):
    g = torch.Generator().manual_seed(seed)
    points = torch.randint(0, 4, (n, k), generator=g).double()  # small grid: many ties
    # add weakly dominated copies: equal in all but one objective
    drop = torch.zeros_like(points)
    drop[torch.arange(n), torch.randint(0, k, (n,), generator=g)] = 1.0
    points = torch.cat([points, points - drop])
    weights = torch.cat(
        [uniform_simplex(64, k, g, dtype=torch.float64), torch.eye(k, dtype=torch.float64)]
    )
    pick = tchebycheff_scalarisation(weights[:, None], points[None]).argmax(-1)  # [W]
    assert non_dominated(points)[pick].all()
