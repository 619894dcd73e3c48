"""Pareto fronts: dominance filter, normalisation, and the two front approximations of Sec. VII.

* :func:`non_dominated_indices`, :func:`normalise`, :func:`normalised_returns` and
  :func:`reference_point` prepare sets of objective vectors for the indicators;
* :func:`front_from_values` (the paper's front from the critic over ``w*``, pruned by k-means) and
  :func:`front_from_returns` (the front of real evaluation rollouts).

Conventions (maximisation, ``[P, K]`` inputs, ``float64`` outputs): see :mod:`cimorl.metrics`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from cimorl.metrics._checks import ArrayLike, as_array, as_points, as_vector
from cimorl.objectives.pareto import non_dominated

__all__ = [
    "front_from_returns",
    "front_from_values",
    "non_dominated_indices",
    "normalise",
    "normalised_returns",
    "reference_point",
]

# k-means restarts in ``front_from_values`` (scikit-learn's ``n_init``)
KMEANS_INIT = 10
# ``reference_point`` lies this far below the smallest return of an objective (on top of the
# margin), so that an objective on which every return is equal still adds volume
REFERENCE_OFFSET = 1e-3


def non_dominated_indices(points: ArrayLike) -> np.ndarray:
    """Sorted row indices of the non-dominated points of a set, one copy of equal points.

    A thin numpy face of :func:`cimorl.objectives.pareto.non_dominated` with ``unique=True``
    (maximisation; the first copy of equal points is kept).

    Args:
        points: ``[P, K]`` objective vectors.

    Returns:
        ``[P']`` ``int64`` indices into ``points``, increasing.

    Examples:
        >>> non_dominated_indices([[1.0, 0.0], [0.4, 0.4], [0.5, 0.5], [0.5, 0.5]]).tolist()
        [0, 2]
    """
    arr = as_points("points", points)
    if arr.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    keep = non_dominated(torch.from_numpy(arr), unique=True)
    return np.flatnonzero(keep.numpy()).astype(np.int64)


def normalise(points: ArrayLike, low: ArrayLike, high: ArrayLike) -> np.ndarray:
    """Min-max normalisation per objective: ``(points - low) / (high - low)``.

    ``low`` maps to 0 and ``high`` to 1; points outside ``[low, high]`` fall outside ``[0, 1]``
    (nothing is clipped). Dominance is unchanged, so a front stays a front.

    Args:
        points: ``[..., K]`` objective vectors.
        low: ``[K]`` (or a scalar for all objectives), the value mapped to 0.
        high: ``[K]`` (or a scalar), the value mapped to 1; ``high > low`` in every objective.

    Returns:
        ``[..., K]`` ``float64``.

    Examples:
        >>> normalise([[0.0, 10.0], [5.0, 20.0]], low=[0.0, 10.0], high=[10.0, 20.0]).tolist()
        [[0.0, 0.0], [0.5, 1.0]]
    """
    arr = as_array("points", points)
    if arr.ndim == 0:
        raise ValueError(f"points must have shape [..., K], got points of shape {arr.shape}")
    k = arr.shape[-1]
    lo, hi = as_vector("low", low, k), as_vector("high", high, k)
    if not (hi > lo).all():
        raise ValueError(
            f"normalisation needs high > low in every objective, got low={lo.tolist()} and "
            f"high={hi.tolist()}"
        )
    return (arr - lo) / (hi - lo)


def normalised_returns(
    returns_by_method: Mapping[str, ArrayLike],
) -> dict[str, np.ndarray]:
    """Returns shifted and scaled to ``[0, 1]`` per objective over all methods and seeds.

    As in the paper's team-size figures: for each objective ``k``, ``low_k`` and ``high_k`` are
    the smallest and the largest return over every method and seed, and every return becomes
    ``(J_k - low_k) / (high_k - low_k)``, so the best run of all scores 1 on each objective. An
    objective on which every run has the same return scores 1 everywhere.

    Args:
        returns_by_method: ``{name: [seeds, K]}`` (a ``[K]`` array is one seed).

    Returns:
        ``{name: [seeds, K]}`` ``float64`` in ``[0, 1]``, in the same order.

    Examples:
        >>> out = normalised_returns({"a": [[0.0, 10.0], [2.0, 30.0]], "b": [[4.0, 20.0]]})
        >>> out["a"].tolist(), out["b"].tolist()
        ([[0.0, 0.0], [0.5, 1.0]], [[1.0, 0.5]])
    """
    if not returns_by_method:
        raise ValueError("returns_by_method must name at least one method, got an empty mapping")
    arrays: dict[str, np.ndarray] = {}
    k: int | None = None  # the objective count, fixed by the first method
    for name, value in returns_by_method.items():
        label = f"returns_by_method[{name!r}]"
        arr = as_array(label, value)
        arr = as_points(label, arr[None] if arr.ndim == 1 else arr, k)
        if arr.shape[0] == 0:
            raise ValueError(
                f"{label} must hold at least one seed, got {label} of shape {arr.shape}"
            )
        arrays[name], k = arr, arr.shape[1]
    stacked = np.concatenate(list(arrays.values()))  # [all seeds, K]
    low, span = stacked.min(axis=0), np.ptp(stacked, axis=0)
    const = span == 0
    return {
        name: np.where(const, 1.0, (arr - low) / np.where(const, 1.0, span))
        for name, arr in arrays.items()
    }


def front_from_values(
    values: ArrayLike,
    n_clusters: int,
    seed: int = 0,
    *,
    scale: bool = True,
    resolution: ArrayLike = 0.0,
    return_index: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Pareto-front approximation from the critic over the weight set, pruned by k-means.

    The paper's method (Sec. VII): the caller evaluates the critic ``V_phi`` for each evaluation
    weight ``w*_m`` (aggregated over the team the way its scenario does), which gives one value
    vector per weight; here the non-dominated vectors are kept (one copy of equal vectors) and,
    when more than ``n_clusters`` remain, pruned by k-means clustering (scikit-learn ``KMeans``,
    ``random_state=seed``, ``n_init=KMEANS_INIT = 10``): each cluster is represented by the front point nearest
    its centroid (Euclidean, in the clustering space), so every returned point is one of the
    given vectors and the result stays non-dominated. Two centroids with the same nearest point
    give one representative, hence *at most* ``n_clusters`` points.

    Args:
        values: ``[W, K]`` value vectors, one per evaluation weight.
        n_clusters: maximum number of representatives, ``>= 1``.
        seed: k-means ``random_state``; the same seed gives the same front.
        scale: cluster on objectives min-max scaled over the front (so that an objective with a
            large range does not decide the clusters alone); the returned points are unscaled.
        resolution: ``[K]`` (or a scalar), in the units of ``values``: vectors that fall in the
            same cell of this grid count as one point (the first kept), and no objective's span
            is scaled up past it. Without it, a critic whose values move by 1e-6 across the
            weights gives ``n_clusters`` copies of its noise and reads as a wide front.
        return_index: also return the rows of ``values`` that were kept.

    Returns:
        ``front [F, K]`` with ``F <= n_clusters``, rows in the order of ``values``; with
        ``return_index=True`` the pair ``(front, index [F])``.

    Examples:
        >>> import numpy as np
        >>> t = np.linspace(0.0, np.pi / 2, 50)
        >>> values = np.stack([np.cos(t), np.sin(t)], axis=1)  # [W=50, K=2], all non-dominated
        >>> front_from_values(values, n_clusters=5, seed=0).shape
        (5, 2)
    """
    if n_clusters < 1:
        raise ValueError(f"n_clusters must be >= 1, got n_clusters={n_clusters}")
    arr = as_points("values", values)
    res = np.broadcast_to(np.asarray(resolution, dtype=np.float64), arr.shape[-1:])
    if not (np.isfinite(res).all() and (res >= 0).all()):
        raise ValueError(f"resolution must be finite and >= 0, got {res.tolist()}")
    index = non_dominated_indices(arr)
    if (res > 0).any():  # one point per occupied cell of the grid
        cells = np.floor(arr[index] / np.where(res > 0, res, 1.0)) * (res > 0)
        index = np.sort(index[np.unique(cells, axis=0, return_index=True)[1]])
    if index.shape[0] > n_clusters:
        x = arr[index]
        if scale:
            low, span = x.min(axis=0), np.maximum(np.ptp(x, axis=0), res)
            x = (x - low) / np.where(span > 0, span, 1.0)
        from sklearn.cluster import KMeans

        km = KMeans(n_clusters=n_clusters, random_state=seed, n_init=KMEANS_INIT).fit(x)
        dist = ((km.cluster_centers_[:, None, :] - x[None, :, :]) ** 2).sum(-1)  # [C, F]
        index = index[np.unique(dist.argmin(axis=1))]
    front = arr[index]
    return (front, index) if return_index else front


def front_from_returns(
    returns: ArrayLike, *, return_index: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Pareto-front approximation from real evaluation rollouts.

    One return vector per evaluation weight ``w*_m``, measured by rolling out the (deterministic)
    policy with the weights fixed to ``w*_m``; the non-dominated vectors are kept (one copy of
    equal vectors). With several episodes per weight (``[W, E, K]``) the episodes are averaged
    first. Compare it with :func:`front_from_values` to see how far the critic is from the
    returns it predicts.

    Args:
        returns: ``[W, K]`` mean returns per weight, or ``[W, E, K]`` returns per episode.
        return_index: also return the weight indices that were kept.

    Returns:
        ``front [F, K]``, rows in the order of the weights; with ``return_index=True`` the pair
        ``(front, index [F])``.

    Examples:
        >>> front_from_returns([[1.0, 0.0], [0.4, 0.4], [0.2, 0.3]]).tolist()
        [[1.0, 0.0], [0.4, 0.4]]
    """
    arr = as_array("returns", returns)
    if arr.ndim == 3:
        if arr.shape[1] == 0:
            raise ValueError(f"returns [W, E, K] needs E >= 1 episodes, got shape {arr.shape}")
        arr = arr.mean(axis=1)
    elif arr.ndim != 2:
        raise ValueError(
            f"returns must have shape [W, K] or [W, E, K], got returns of shape {arr.shape}"
        )
    index = non_dominated_indices(arr)
    front = arr[index]
    return (front, index) if return_index else front


def reference_point(returns: ArrayLike, margin: float = 0.1) -> np.ndarray:
    """A hypervolume reference point below every given return vector ``[P, K]``.

    ``min - (margin * range + REFERENCE_OFFSET)`` per objective (``REFERENCE_OFFSET = 1e-3``):
    every point then dominates it, and a point at an objective's minimum still adds volume.
    Record it with the results: hypervolumes are comparable only on one reference point.

    Args:
        returns: ``[P, K]`` return vectors, ``P >= 1``.
        margin: share of each objective's range to step below its minimum.

    Returns:
        ``[K]`` ``float64``.

    Examples:
        >>> reference_point([[0.0, 2.0], [1.0, 1.0]]).round(4).tolist()
        [-0.101, 0.899]
    """
    returns = np.asarray(returns, dtype=np.float64)
    if returns.ndim != 2 or returns.shape[0] == 0:
        raise ValueError(f"returns must be [P, K] with P >= 1, got {list(returns.shape)}")
    low, high = returns.min(0), returns.max(0)
    return low - margin * (high - low) - REFERENCE_OFFSET
