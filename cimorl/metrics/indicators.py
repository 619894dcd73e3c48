"""Pareto-front indicators of the paper's Sec. VII: hypervolume, sparsity, spacing, diversity, utility.

Each indicator takes a set of objective vectors ``[P, K]`` (maximised) as it is;
:func:`pareto_metrics` first keeps the non-dominated points (one copy of equal points), the set
the paper measures, and returns every indicator with the settings used. Conventions: see
:mod:`cimorl.metrics`; definitions and directions: ``docs/metrics.md``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
import torch

from cimorl.metrics._checks import ArrayLike, as_array, as_points, as_vector
from cimorl.metrics.fronts import non_dominated_indices, normalise
from cimorl.objectives.scalarisation import linear_scalarisation, tchebycheff_scalarisation

__all__ = [
    "cardinality",
    "diversity",
    "expected_utility",
    "hypervolume",
    "pareto_metrics",
    "spacing",
    "sparsity",
]

UtilityKind = Literal["tchebycheff", "linear"]
Normalisation = tuple[ArrayLike, ArrayLike] | Mapping[str, ArrayLike]


def hypervolume(points: ArrayLike, ref_point: ArrayLike) -> float:
    """Hypervolume of a set of points to be maximised, computed by moocore.

    The Lebesgue measure of the region dominated by the points and bounded below by
    ``ref_point``: ``HV = vol( union_p [ref, p] )``. moocore minimises, so it receives
    ``-points`` and ``-ref_point`` (the same convention as morl-baselines with pymoo's ``HV``).
    Points that do not strictly dominate the reference (``p_k <= ref_k`` in some objective) and
    dominated points contribute nothing. An empty set has hypervolume 0, whether it is given as
    ``[P=0, K]`` or as ``[]`` (shape ``(0,)``); the latter needs a ``[K]`` reference point (a
    scalar one cannot tell ``K``, and raises).

    Args:
        points: ``[P, K]`` objective vectors (returns, values), maximised.
        ref_point: ``[K]`` (or a scalar for all objectives), a lower bound the front dominates.

    Returns:
        The hypervolume, ``>= 0``.

    Examples:
        >>> hypervolume([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0]], ref_point=[0.0, 0.0])
        6.0
        >>> hypervolume([], ref_point=[0.0, 0.0])
        0.0
    """
    arr = as_array("points", points)
    if arr.ndim == 1 and arr.size == 0:  # no points; K comes from the reference point
        ref = as_array("ref_point", ref_point)
        if ref.ndim != 1 or ref.size == 0:
            raise ValueError(
                "hypervolume of an empty set given as shape (0,) needs ref_point of shape [K] to "
                f"know K, got ref_point of shape {ref.shape}"
            )
        return 0.0
    arr = as_points("points", arr)
    ref = as_vector("ref_point", ref_point, arr.shape[1])
    arr = arr[(arr > ref).all(axis=1)]  # only points strictly dominating the reference count
    if arr.shape[0] == 0:
        return 0.0
    import moocore

    return float(moocore.hypervolume(-arr, ref=-ref))


def sparsity(front: ArrayLike) -> float:
    """Sparsity of a front, as PGMORL and morl-baselines define it (lower is denser).

    For each objective the front's values are sorted and the squared gaps between neighbours
    are summed; the sums are added over objectives and divided by ``n - 1``::

        S = 1 / (n - 1) * sum_k sum_i (f~_k[i + 1] - f~_k[i])^2

    with ``f~_k`` the sorted values of objective ``k``. 0 for fewer than 2 points. In the units
    of the objectives squared; normalise the front first to compare objectives of different
    scales. Note (morl-baselines warns too): a front with few points spread far apart has a large
    sparsity, one with many points packed together a small one, so read it next to the
    hypervolume and the cardinality.

    Args:
        front: ``[P, K]``, usually non-dominated points.

    Returns:
        ``S >= 0``.

    Examples:
        >>> sparsity([[0.0, 2.0], [1.0, 1.0], [2.0, 0.0]])  # (1 + 1 + 1 + 1) / 2
        2.0
    """
    arr = as_points("front", front)
    n = arr.shape[0]
    if n < 2:
        return 0.0
    gaps = np.diff(np.sort(arr, axis=0), axis=0)  # [n - 1, K]
    return float((gaps**2).sum() / (n - 1))


def spacing(front: ArrayLike) -> float:
    """Schott's spacing (1995): the spread of nearest-neighbour distances (0 = evenly spaced).

    With ``d_i = min_{j != i} sum_k |f_k^i - f_k^j|`` the Manhattan (L1) distance from point
    ``i`` to its nearest neighbour in the set, as in Schott's definition, and ``d_bar`` their
    mean::

        SP = sqrt( 1 / (n - 1) * sum_i (d_bar - d_i)^2 )

    0 for fewer than 2 points. Lower is better: equal gaps between neighbours give 0.

    Args:
        front: ``[P, K]``, usually non-dominated points.

    Returns:
        ``SP >= 0``, in the units of the objectives.

    Examples:
        >>> round(spacing([[0.0, 3.0], [1.0, 2.0], [3.0, 0.0]]), 6)  # d = (2, 2, 4): sqrt(4/3)
        1.154701
    """
    arr = as_points("front", front)
    n = arr.shape[0]
    if n < 2:
        return 0.0
    dist = np.abs(arr[:, None, :] - arr[None, :, :]).sum(-1)  # [n, n] L1
    np.fill_diagonal(dist, np.inf)
    d = dist.min(axis=1)  # [n]
    return float(np.sqrt(((d - d.mean()) ** 2).sum() / (n - 1)))


def diversity(front: ArrayLike) -> float:
    """Diversity of a front: the mean Euclidean distance between two distinct points (higher = wider).

    ::

        D = 2 / (n (n - 1)) * sum_{i < j} || f^i - f^j ||_2

    0 for fewer than 2 points. The paper cites MO-MIX for its diversity metric, whose formula we
    could not recover; this is the standard mean pairwise distance. It grows with the extent of
    the front (its direction, higher = more diverse, matches how the paper reads its diversity
    curves), in the units of the objectives. Unlike Deb's spread ``Delta`` it needs no reference
    front. See ``docs/metrics.md``.

    Args:
        front: ``[P, K]``, usually non-dominated points.

    Returns:
        ``D >= 0``.

    Examples:
        >>> diversity([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]])  # (5 + 10 + 5) / 3
        6.666666666666667
    """
    arr = as_points("front", front)
    n = arr.shape[0]
    if n < 2:
        return 0.0
    dist = np.sqrt(((arr[:, None, :] - arr[None, :, :]) ** 2).sum(-1))  # [n, n]
    return float(dist[np.triu_indices(n, k=1)].mean())


def cardinality(points: ArrayLike) -> int:
    """Number of distinct non-dominated points of a set (morl-baselines' cardinality).

    Args:
        points: ``[P, K]``.

    Returns:
        The size of the non-dominated subset, equal points counted once.

    Examples:
        >>> cardinality([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.0, 0.5]])
        2
    """
    return int(non_dominated_indices(points).shape[0])


def expected_utility(
    front: ArrayLike,
    weights: ArrayLike,
    utility: UtilityKind = "tchebycheff",
    rho: float = 0.01,
    reference: ArrayLike | None = None,
) -> float:
    """Expected utility over a weight set: ``EU = mean_w max_{J in front} U(w, J)``.

    The ESR expected utility of the paper's Sec. VII over the evaluation weights ``w*``: for each
    weight the best point of the front (the policy, or the conditioned policy, that the weight
    selects), its utility, averaged over the weights. The utility ``U`` is
    :func:`~cimorl.objectives.scalarisation.tchebycheff_scalarisation` (the augmented
    Tchebycheff utility of Eq. (3), ``min_i w_i J_i + rho sum_i J_i``, the default) or
    :func:`~cimorl.objectives.scalarisation.linear_scalarisation` (``sum_i w_i J_i``, the
    MOMAPPO / morl-baselines ``eum``). Both are maximised. The Tchebycheff utility measures
    returns from 0 (the paper assumes ``J >= 0``); for returns that can be negative pass a lower
    bound ``reference`` and ``J - reference`` is scalarised (by both utilities).

    Args:
        front: ``[P, K]``, at least one point; the returns or values of the policies.
        weights: ``[W, K]``, at least one weight, on the simplex; the evaluation set ``w*``.
        utility: ``"tchebycheff"`` or ``"linear"``.
        rho: Tchebycheff augmentation coefficient, ``>= 0`` (unused by ``"linear"``).
        reference: optional ``[K]`` lower bound subtracted from the returns.

    Returns:
        The expected utility.

    Examples:
        >>> front = [[1.0, 0.0], [0.4, 0.4]]
        >>> w = [[0.5, 0.5], [0.8, 0.2]]
        >>> round(expected_utility(front, w, rho=0.0), 6)  # (0.2 + 0.08) / 2
        0.14
        >>> round(expected_utility(front, w, utility="linear"), 6)  # (0.5 + 0.8) / 2
        0.65
    """
    if utility not in ("tchebycheff", "linear"):
        raise ValueError(f"utility must be 'tchebycheff' or 'linear', got utility={utility!r}")
    j = as_points("front", front)
    k = j.shape[1]
    w = as_points("weights", weights, k)
    if j.shape[0] == 0 or w.shape[0] == 0:
        raise ValueError(
            f"expected_utility needs at least one point and one weight, got front of shape "
            f"{j.shape} and weights of shape {w.shape}"
        )
    jt = torch.from_numpy(j).unsqueeze(0)  # [1, P, K]
    wt = torch.from_numpy(w).unsqueeze(1)  # [W, 1, K]
    ref = None if reference is None else torch.from_numpy(as_vector("reference", reference, k))
    if utility == "tchebycheff":
        u = tchebycheff_scalarisation(wt, jt, rho=rho, reference=ref)  # [W, P]
    else:
        u = linear_scalarisation(wt, jt if ref is None else jt - ref)  # [W, P]
    return float(u.amax(-1).mean())


def _resolve_normalisation(
    normalisation: Normalisation | None, k: int
) -> tuple[np.ndarray, np.ndarray] | None:
    if normalisation is None:
        return None
    if isinstance(normalisation, Mapping):
        if set(normalisation) != {"low", "high"}:
            raise ValueError(
                "normalisation must be None, (low, high) or {'low': ..., 'high': ...}, got keys "
                f"{sorted(normalisation)}"
            )
        low, high = normalisation["low"], normalisation["high"]
    else:
        if len(normalisation) != 2:
            raise ValueError(
                "normalisation must be None, (low, high) or {'low': ..., 'high': ...}, got a "
                f"sequence of length {len(normalisation)}"
            )
        low, high = normalisation
    return as_vector("normalisation low", low, k), as_vector("normalisation high", high, k)


def pareto_metrics(
    points: ArrayLike,
    weights: ArrayLike,
    ref_point: ArrayLike,
    normalisation: Normalisation | None = None,
    *,
    utility: UtilityKind = "tchebycheff",
    rho: float = 0.01,
    reference: ArrayLike | None = None,
) -> dict[str, Any]:
    """All the metrics of the paper's Sec. VII on one set of points, with the settings used.

    The points are normalised first when ``normalisation=(low, high)`` is given
    (:func:`normalise`), then reduced to their non-dominated subset (one copy of equal points),
    the front; every metric is computed on that front, in the normalised space if any:
    ``ref_point`` and ``reference`` are points of that space too (e.g. ``ref_point=0`` for
    ``low``). The result is JSON-serialisable, so it can be written with the results.

    Args:
        points: ``[P, K]`` objective vectors (e.g. from :func:`front_from_values` or
            :func:`front_from_returns`); dominated points are dropped here.
        weights: ``[W, K]`` evaluation weights ``w*`` for the expected utility.
        ref_point: ``[K]`` (or a scalar) hypervolume reference point.
        normalisation: ``None``, ``(low, high)`` or ``{"low": ..., "high": ...}``, each ``[K]``.
        utility: ``"tchebycheff"`` or ``"linear"``, see :func:`expected_utility`.
        rho: Tchebycheff augmentation coefficient.
        reference: optional ``[K]`` lower bound for the utility, see :func:`expected_utility`.

    Returns:
        ``{"hypervolume", "sparsity", "spacing", "diversity", "expected_utility": float,
        "cardinality", "num_points": int, "front": [[float] * K] * cardinality,
        "ref_point": [float] * K, "normalisation": None | {"low": [...], "high": [...]},
        "utility": str, "rho": float, "utility_reference": None | [float] * K}``.
        ``num_points`` is the number of input points, ``cardinality`` the front's size.

    Examples:
        >>> m = pareto_metrics([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0], [1.0, 1.0]],
        ...                    weights=[[0.5, 0.5]], ref_point=[0.0, 0.0])
        >>> m["hypervolume"], m["cardinality"], m["num_points"], m["sparsity"]
        (6.0, 3, 4, 2.0)
    """
    arr = as_points("points", points)
    k = arr.shape[1]
    bounds = _resolve_normalisation(normalisation, k)
    if bounds is not None:
        arr = normalise(arr, *bounds)
    ref = as_vector("ref_point", ref_point, k)
    w = as_points("weights", weights, k)
    ureference = None if reference is None else as_vector("reference", reference, k)
    front = arr[non_dominated_indices(arr)]
    return {
        "hypervolume": hypervolume(front, ref),
        "sparsity": sparsity(front),
        "spacing": spacing(front),
        "diversity": diversity(front),
        "expected_utility": expected_utility(
            front, w, utility=utility, rho=rho, reference=ureference
        ),
        "cardinality": int(front.shape[0]),
        "num_points": int(arr.shape[0]),
        "front": front.tolist(),
        "ref_point": ref.tolist(),
        "normalisation": None
        if bounds is None
        else {"low": bounds[0].tolist(), "high": bounds[1].tolist()},
        "utility": utility,
        "rho": float(rho),
        "utility_reference": None if ureference is None else ureference.tolist(),
    }
