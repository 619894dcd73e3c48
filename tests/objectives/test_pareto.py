"""Tests of cimorl.objectives.pareto: dominance, crowding, the archive, utopia, assignment, regret."""

from __future__ import annotations

import doctest
import io

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import cimorl.objectives.pareto as pareto
from cimorl.objectives import (
    ParetoArchive,
    crowding_distance,
    non_dominated,
    normalised_deviation,
    uniform_simplex,
)

HYP = settings(max_examples=30, deadline=None)


def test_doctests():
    result = doctest.testmod(pareto, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def _dominates(a: list[float], b: list[float]) -> bool:
    return all(x >= y for x, y in zip(a, b, strict=True)) and any(
        x > y for x, y in zip(a, b, strict=True)
    )


def _covered(v: list[float], front: list[list[float]]) -> bool:
    """v equals or is dominated by a front vector."""
    return any(all(x >= y for x, y in zip(f, v, strict=True)) for f in front)


def _random_front(seed: int, n: int = 40, k: int = 3) -> ParetoArchive:
    g = torch.Generator().manual_seed(seed)
    archive = ParetoArchive(k, capacity=64, num_weights=50, seed=seed)
    points = torch.rand(n, k, generator=g, dtype=torch.float64)
    points = points / points.norm(dim=-1, keepdim=True) * 2.0 - 0.5  # near a sphere: many on PF
    archive.insert(points)
    return archive


# --------------------------------------------------------------------------- uniform_simplex
def test_uniform_simplex_is_seeded_and_uniform():
    a = uniform_simplex(20000, 3, torch.Generator().manual_seed(0))
    b = uniform_simplex(20000, 3, torch.Generator().manual_seed(0))
    c = uniform_simplex(20000, 3, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == (20000, 3) and (a >= 0).all()
    torch.testing.assert_close(a.sum(-1), torch.ones(20000))
    # Dirichlet(1, 1, 1): mean 1/3, and P(w_1 < 1/2) = 1 - (1/2)^2 = 3/4
    torch.testing.assert_close(a.mean(0), torch.full((3,), 1 / 3), atol=0.01, rtol=0)
    assert abs((a[:, 0] < 0.5).float().mean().item() - 0.75) < 0.01
    assert uniform_simplex(4, 1).eq(1).all()
    with pytest.raises(ValueError, match="k >= 1"):
        uniform_simplex(3, 0)


# --------------------------------------------------------------------------- non_dominated
def test_non_dominated_hand_example_and_duplicates():
    p = torch.tensor([[1.0, 0.0], [0.5, 0.5], [0.5, 0.5], [0.5, 0.4], [0.0, 1.0]])
    assert non_dominated(p).tolist() == [True, True, True, False, True]
    assert non_dominated(p, unique=True).tolist() == [True, True, False, False, True]
    mask = torch.tensor([True, False, True, True, True])  # the first copy is padding
    assert non_dominated(p, mask, unique=True).tolist() == [True, False, True, False, True]


@HYP
@given(seed=st.integers(0, 2**16), b=st.integers(1, 3), n=st.integers(1, 9), k=st.integers(1, 4))
def test_non_dominated_matches_brute_force_batched(seed, b, n, k):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randint(0, 3, (b, n, k), generator=g).float()  # [B, P, K], with ties
    mask = non_dominated(pts)
    assert mask.shape == (b, n)
    for i in range(b):
        rows = pts[i].tolist()
        expected = [not any(_dominates(q, p) for q in rows) for p in rows]
        assert mask[i].tolist() == expected


def test_non_dominated_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\[\.\.\., P, K\].*\(3,\)"):
        non_dominated(torch.zeros(3))
    with pytest.raises(ValueError, match=r"mask of shape \(2,\).*points of shape \(3, 2\)"):
        non_dominated(torch.zeros(3, 2), torch.ones(2, dtype=torch.bool))


def test_crowding_distance():
    pts = torch.tensor([[0.0, 1.0], [0.4, 0.6], [0.5, 0.5], [1.0, 0.0]])
    d = crowding_distance(pts)
    assert torch.isinf(d[[0, 3]]).all()
    torch.testing.assert_close(d[1:3], torch.tensor([1.0, 1.2]))
    assert torch.isinf(crowding_distance(pts[:2])).all()
    with pytest.raises(ValueError, match=r"\[P, K\]"):
        crowding_distance(pts[None])


# --------------------------------------------------------------------------- archive invariants
_batches = st.lists(
    st.lists(st.lists(st.integers(0, 4), min_size=3, max_size=3), min_size=1, max_size=12),
    min_size=1,
    max_size=6,
)


@HYP
@given(batches=_batches, capacity=st.sampled_from([6, 9, 14, 1000]), k=st.sampled_from([2, 3]))
def test_archive_invariants(batches, capacity, k):
    archive = ParetoArchive(k, capacity=capacity, num_weights=8)
    inserted: list[list[float]] = []
    previous_utopia = archive.utopia.clone()
    for batch in batches:
        values = torch.tensor(batch, dtype=torch.float32)[:, :k]
        # what an unbounded archive would hold after this insertion
        unbounded = ParetoArchive(k, capacity=1000, weights=archive.weights)
        unbounded.insert(torch.cat([archive.front, values]))
        kept = archive.insert(values)
        inserted += values.tolist()
        # the nadir is the running minimum of everything inserted, the front's or not
        unbounded.nadir.copy_(torch.tensor(inserted).amin(0))
        front = archive.front
        front_rows = front.tolist()
        # 1. no entry is dominated by, or equal to, another entry
        assert non_dominated(front, unique=True).all()
        # 2. the capacity bound
        assert len(archive) <= capacity
        # kept vectors are entries
        for v in values[kept].tolist():
            assert v in front_rows
        # 3. without truncation: the entries are the distinct non-dominated inserted vectors
        if int(archive.num_evicted) == 0:
            assert all(_covered(v, front_rows) for v in inserted)
            distinct = {tuple(v) for v in inserted}
            expected = {
                v for v in distinct if not any(_dominates(list(q), list(v)) for q in distinct)
            }
            assert {tuple(v) for v in front_rows} == expected
        else:
            assert len(archive) == capacity  # truncation only happens at the bound
        # eviction keeps what the assignment needs when capacity >= M + 2 K
        if capacity >= 8 + 2 * k:
            torch.testing.assert_close(
                archive.deviation_matrix().amin(-1), unbounded.deviation_matrix().amin(-1)
            )
        # 4. utopia: monotone, the running maximum, and held by the front (extremes survive)
        assert (archive.utopia >= previous_utopia).all()
        running_max = torch.tensor(inserted).amax(0)
        torch.testing.assert_close(archive.utopia, running_max)
        torch.testing.assert_close(front.amax(0), running_max)
        previous_utopia = archive.utopia.clone()
        # 5. nadir: the running minimum of every inserted vector, so the range only widens
        torch.testing.assert_close(archive.nadir, torch.tensor(inserted).amin(0))
    assert int(archive.num_inserted) == len(inserted)


def test_batch_insert_equals_sequential_insert_without_eviction():
    g = torch.Generator().manual_seed(4)
    pts = torch.randint(0, 6, (60, 3), generator=g).float()
    batch, seq = ParetoArchive(3, capacity=128), ParetoArchive(3, capacity=128)
    batch.insert(pts)
    for p in pts:
        seq.insert(p)
    assert {tuple(v) for v in batch.front.tolist()} == {tuple(v) for v in seq.front.tolist()}


def test_eviction_keeps_capacity_extremes_and_the_assigned_points():
    t = torch.linspace(0, 1, 101)
    line = torch.stack([t, 1 - t], -1)  # 101 mutually non-dominated points
    archive = ParetoArchive(2, capacity=12, num_weights=8)  # capacity >= M + 2 K
    unbounded = ParetoArchive(2, capacity=128, weights=archive.weights)
    kept = archive.insert(line)
    unbounded.insert(line)
    assert len(archive) == 12 and int(archive.num_evicted) == 89 and int(kept.sum()) == 12
    first = archive.front[:, 0].sort().values
    assert first[0] == 0 and first[-1] == 1  # extremes kept
    # the assigned points survive: every w* keeps its optimal deviation
    torch.testing.assert_close(
        archive.deviation_matrix().amin(-1), unbounded.deviation_matrix().amin(-1), rtol=0, atol=0
    )
    # a dominating point replaces what it dominates
    archive.insert(torch.tensor([[2.0, 2.0]]))
    assert archive.front.tolist() == [[2.0, 2.0]]
    torch.testing.assert_close(archive.utopia, torch.tensor([2.0, 2.0]))


def test_eviction_falls_back_to_crowding_and_recency():
    t = torch.arange(17) / 16  # dyadic: exactly equal crowding distances
    line = torch.stack([t, 1 - t], -1)
    archive = ParetoArchive(2, capacity=5, weights=torch.tensor([[0.5, 0.5]]))
    archive.insert(line)
    # the two extremes, the point that w* = (0.5, 0.5) selects, then (equal crowding) the newest
    assert sorted(archive.front[:, 0].tolist()) == [0.0, 0.5, 0.875, 0.9375, 1.0]
    # crowding over {0, .25, .5, .875, .9375, 1}: .9375 is the most crowded and goes
    archive.insert(torch.tensor([[0.25, 0.75]]))
    assert sorted(archive.front[:, 0].tolist()) == [0.0, 0.25, 0.5, 0.875, 1.0]
    assert int(archive.num_evicted) == 12 + 1


def test_utopia_update_by_hand_is_monotone():
    archive = ParetoArchive(2, capacity=8)
    archive.insert(torch.tensor([[1.0, -1.0]]))
    archive.update_utopia(torch.tensor([[0.0, 3.0], [-5.0, -5.0]]))
    torch.testing.assert_close(archive.utopia, torch.tensor([1.0, 3.0]))
    archive.update_utopia(torch.tensor([-9.0, -9.0]))  # never decreases
    torch.testing.assert_close(archive.utopia, torch.tensor([1.0, 3.0]))
    archive.insert(torch.tensor([[4.0, -2.0]]), update_utopia=False)
    torch.testing.assert_close(archive.utopia, torch.tensor([1.0, 3.0]))
    archive.update_utopia()
    torch.testing.assert_close(archive.utopia, torch.tensor([4.0, 3.0]))


def test_insert_returns_the_batch_shape_and_rejects_bad_values():
    archive = ParetoArchive(3, capacity=16)
    kept = archive.insert(torch.rand(2, 5, 3, generator=torch.Generator().manual_seed(0)))
    assert kept.shape == (2, 5) and kept.dtype == torch.bool
    with pytest.raises(ValueError, match=r"K=3.*\(4, 2\)"):
        archive.insert(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="finite"):
        archive.insert(torch.tensor([[0.0, float("nan"), 1.0]]))
    with pytest.raises(ValueError, match="capacity"):
        ParetoArchive(3, capacity=5)
    with pytest.raises(ValueError, match=r"weights.*\(4, 2\)"):
        ParetoArchive(3, weights=torch.ones(4, 2))
    with pytest.raises(ValueError, match="simplex"):
        ParetoArchive(2, weights=torch.ones(4, 2))
    with pytest.raises(ValueError, match="simplex"):
        ParetoArchive(2, weights=torch.tensor([[1.5, -0.5]]))


def test_empty_archive_raises():
    archive = ParetoArchive(2, capacity=8)
    assert len(archive) == 0 and torch.isinf(archive.utopia).all()
    for call in (archive.assignment, lambda: archive.project(torch.zeros(2))):
        with pytest.raises(ValueError, match="empty"):
            call()
    with pytest.raises(ValueError, match="empty"):
        archive.regret(torch.full((2,), 0.5), torch.zeros(2))


# --------------------------------------------------------------------------- state_dict
def test_state_dict_round_trip():
    archive = _random_front(0)
    archive.insert(torch.randn(10, 3, generator=torch.Generator().manual_seed(9)))
    buffer = io.BytesIO()
    torch.save(archive.state_dict(), buffer)
    buffer.seek(0)
    restored = ParetoArchive(3, capacity=64, num_weights=50, seed=123)  # other w*
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    for name, value in archive.state_dict().items():
        assert torch.equal(restored.state_dict()[name], value), name
    assert set(archive.state_dict()) == {
        "values", "stamps", "size", "num_inserted", "num_evicted", "utopia", "nadir",
        "range_floor", "weights",
    }  # fmt: skip
    # both continue identically
    more = torch.randn(30, 3, generator=torch.Generator().manual_seed(10)) + 0.5
    assert torch.equal(archive.insert(more), restored.insert(more))
    assert torch.equal(archive.front, restored.front)
    torch.testing.assert_close(
        archive.regret(archive.weights[:7], more[:7]),
        restored.regret(restored.weights[:7], more[:7]),
    )


def test_weights_are_seeded_and_float64_works():
    a, b = ParetoArchive(4, num_weights=500, seed=3), ParetoArchive(4, num_weights=500, seed=3)
    assert a.weights.shape == (500, 4) and torch.equal(a.weights, b.weights)
    assert not torch.equal(a.weights, ParetoArchive(4, seed=4).weights)
    archive = ParetoArchive(2, capacity=8, dtype=torch.float64)
    archive.insert(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))  # float32 in, float64 stored
    assert archive.front.dtype == torch.float64
    assert archive.regret(torch.tensor([0.3, 0.7]), torch.tensor([0.1, 0.2])).dtype == torch.float64


# --------------------------------------------------------------------------- assignment, projection
@pytest.mark.parametrize("normalisation", ["range", "paper"])
def test_assignment_is_the_argmin_of_the_deviation(normalisation):
    archive = _random_front(1)
    archive.normalisation = normalisation
    index, v_star = archive.assignment()
    m = archive.weights.shape[0]
    assert index.shape == (m,) and v_star.shape == (m, 3)
    torch.testing.assert_close(v_star, archive.front[index])
    # brute force: L_{w*_m}(V*_m) <= L_{w*_m}(V) for every entry V
    for i in range(m):
        losses = normalised_deviation(
            archive.weights[i],
            archive.front,
            archive.utopia,
            nadir=archive.nadir,
            normalisation=normalisation,
        )
        assert losses[index[i]] == losses.min()
    assert archive.supported()[index].all()
    assert int(archive.supported().sum()) == index.unique().numel()


def test_projection():
    archive = ParetoArchive(2, capacity=8)
    archive.insert(torch.tensor([[0.0, 1.0], [0.5, 0.5], [1.0, 0.0]]))
    index, proj = archive.project(torch.tensor([[[0.6, 0.3], [0.1, 0.8]]]))  # [1, 2, K]
    assert index.shape == (1, 2) and proj.shape == (1, 2, 2)
    assert proj.tolist() == [[[0.5, 0.5], [0.0, 1.0]]]
    # every entry projects onto itself
    index, proj = archive.project(archive.front)
    assert torch.equal(index, torch.arange(3)) and torch.equal(proj, archive.front)
    # supported_only never returns an entry that no w* is assigned to
    rand = _random_front(2)
    idx, _ = rand.project(torch.randn(50, 3), supported_only=True)
    assert rand.supported()[idx].all()


# --------------------------------------------------------------------------- regret
def _brute_force_regret(archive: ParetoArchive, w_hat: torch.Tensor, v: torch.Tensor, kind: str):
    """Paper Sec. IV-B with loops, for one w_hat [K] and one V [K]."""
    front, u, ws = archive.front, archive.utopia, archive.weights

    def loss(w, value):
        return normalised_deviation(
            w, value, u, nadir=archive.nadir, normalisation=archive.normalisation, eps=archive.eps
        )

    assign = [int(loss(w, front).argmin()) for w in ws]
    supported = sorted(set(assign))
    target = min(supported, key=lambda c: (float((front[c] - v).norm()), c))
    optimal = [i for i, c in enumerate(assign) if c == target]
    if kind == "selection":
        chosen = int(loss(w_hat, front).argmin())
        return min(float(loss(ws[i], front[chosen]) - loss(ws[i], front[target])) for i in optimal)
    return min(float(loss(ws[i], front[target]) - loss(w_hat, front[target])) for i in optimal)


@pytest.mark.parametrize("normalisation", ["range", "paper"])
@pytest.mark.parametrize("kind", ["selection", "paper"])
def test_regret_matches_brute_force(kind, normalisation):
    archive = _random_front(5, n=25)
    archive.normalisation = normalisation
    g = torch.Generator().manual_seed(6)
    w_hat = uniform_simplex(12, 3, g)
    v = torch.rand(12, 3, generator=g) * 2 - 0.5
    r = archive.regret(w_hat, v, kind=kind)
    assert r.shape == (12,)
    for i in range(12):
        assert r[i].item() == pytest.approx(
            _brute_force_regret(archive, w_hat[i], v[i], kind), abs=1e-6
        )


def test_regret_is_zero_at_the_optimal_weights():
    archive = _random_front(7)
    index, v_star = archive.assignment()
    # w_hat = w*_m and V^pi = V*_m for every m at once: zero regret
    assert archive.regret(archive.weights, v_star).abs().max() == 0
    # for any V^pi, every optimal w* of its projection has zero regret
    v = torch.randn(20, 3, generator=torch.Generator().manual_seed(8))
    target, _ = archive.project(v, supported_only=True)  # [20]
    optimal = index[:, None] == target[None, :]  # [M, 20]: w*_m is optimal for the projection
    r = archive.regret(archive.weights[:, None, :], v[None])  # [M, 20] by broadcasting
    assert r.shape == optimal.shape
    assert r[optimal].abs().max() == 0
    assert (r[~optimal] > 0).any()  # the regret is not trivially zero


@HYP
@given(seed=st.integers(0, 2**16), k=st.integers(2, 4), n=st.integers(1, 30))
def test_regret_is_non_negative(seed, k, n):
    g = torch.Generator().manual_seed(seed)
    archive = ParetoArchive(k, capacity=16, num_weights=40, seed=seed)
    archive.insert(torch.randn(n, k, generator=g))
    w_hat = uniform_simplex(25, k, g)
    v = torch.randn(25, k, generator=g) * 2
    r = archive.regret(w_hat, v)
    assert r.shape == (25,) and torch.isfinite(r).all() and (r >= 0).all()
    # the printed formula is not sign-definite: only check that it is finite
    assert torch.isfinite(archive.regret(w_hat, v, kind="paper")).all()


def test_regret_shapes_and_errors():
    archive = _random_front(9)
    r = archive.regret(uniform_simplex(6, 3).reshape(2, 3, 3), torch.randn(2, 3, 3))  # [*B, N, K]
    assert r.shape == (2, 3) and not r.requires_grad
    v = torch.randn(4, 3, requires_grad=True)
    assert not archive.regret(torch.full((4, 3), 1 / 3), v).requires_grad
    with pytest.raises(ValueError, match="kind"):
        archive.regret(torch.full((3,), 1 / 3), torch.zeros(3), kind="other")
    with pytest.raises(ValueError, match=r"weights.*\(2,\)"):
        archive.regret(torch.full((2,), 0.5), torch.zeros(3))
    with pytest.raises(ValueError, match="do not broadcast"):
        archive.regret(torch.full((4, 3), 1 / 3), torch.zeros(5, 3))


# --------------------------------------------------------------------------- range floor
def test_range_floor_bounds_the_deviation_of_a_flat_objective():
    """An objective that barely varies (range 0.03) holds no deviation of ~1 once floored."""
    values = torch.tensor([[10.0, 0.00], [0.0, 0.03], [5.0, 0.01]])
    plain = ParetoArchive(2, capacity=8, num_weights=4, seed=0)
    floored = ParetoArchive(2, capacity=8, num_weights=4, seed=0, range_floor=1.0)
    plain.insert(values)
    floored.insert(values)
    w = torch.tensor([0.5, 0.5])
    v = torch.tensor([10.0, 0.0])  # best on objective 0, worst (by 0.03) on objective 1
    d_plain = plain._deviation(w, v)
    d_floored = floored._deviation(w, v)
    # without the floor the 0.03 gap weighs like the whole 10-unit range of objective 0
    assert d_plain > 0.4
    assert d_floored == pytest.approx(0.5 * 0.03 / 1.0, rel=1e-4)
    # a range already wider than the floor is unchanged: objective 0's scale is 10 in both
    torch.testing.assert_close(floored.scale()[0], plain.scale()[0])
    assert floored.scale()[1] == pytest.approx(1.0, rel=1e-4)
    assert (floored.deviation_nadir() <= floored.utopia - 1.0 + 1e-6).all()
    # the floor is a buffer: it travels with the state dict
    again = ParetoArchive(2, capacity=8, num_weights=4, seed=0)
    again.load_state_dict(floored.state_dict())
    torch.testing.assert_close(again.scale(), floored.scale())


def test_range_floor_rejects_bad_values():
    with pytest.raises(ValueError, match="range_floor must be a scalar or \\[2\\]"):
        ParetoArchive(2, range_floor=torch.ones(3))
    with pytest.raises(ValueError, match="finite and >= 0"):
        ParetoArchive(2, range_floor=-1.0)
