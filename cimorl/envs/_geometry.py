"""Geometry shared by the scenario cores: exact pair distances, differences and sums.

The motion model (:class:`~cimorl.sim.dynamics.PDDynamics`) lives below the envs, in
:mod:`cimorl.sim.dynamics`.
"""

from __future__ import annotations

import torch

__all__ = ["PairDifference", "PairSum", "pairwise_distance"]


def pairwise_distance(a: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """Euclidean distances ``[..., n, m]`` between the points of ``a`` [..., n, d] and ``b`` [..., m, d].

    Computed from the differences (not ``cdist``'s matrix trick) so that it is exact, symmetric,
    and exactly 0 on the diagonal when ``b`` is ``a``.
    """
    b = a if b is None else b
    return (a.unsqueeze(-2) - b.unsqueeze(-3)).norm(dim=-1)


class PairDifference:
    """Differences ``x[a_p] - x[b_p]`` and their norms for a fixed list of index pairs.

    Small point sets (a few agents per env, many envs) make broadcasted ``x[:, :, None] - x[:, None]``
    slow on CPU: the innermost dims are tiny. Here both are one matrix product over the flattened
    points, with ±1 / 0 coefficients, so each difference is exactly the rounded ``x_a - x_b``;
    the squared norms are a second product that sums coordinates.

    Args:
        index_a: ``[P]`` indices of the first point of each pair.
        index_b: ``[P]`` indices of the second point of each pair.
        n_points: number of points per batch element.
        dim: coordinates per point.
    """

    def __init__(self, index_a: torch.Tensor, index_b: torch.Tensor, n_points: int, dim: int):
        index_a, index_b = torch.as_tensor(index_a), torch.as_tensor(index_b)
        n_pairs = index_a.numel()
        diff = torch.zeros(n_points, dim, n_pairs, dim)
        coord = torch.arange(dim)
        pair = torch.arange(n_pairs)
        diff[index_a[:, None], coord, pair[:, None], coord] += 1.0
        diff[index_b[:, None], coord, pair[:, None], coord] -= 1.0
        self.n_pairs, self.n_points, self.dim = n_pairs, n_points, dim
        self._diff = {torch.device("cpu"): diff.reshape(n_points * dim, n_pairs * dim)}
        self._sum = {torch.device("cpu"): torch.eye(n_pairs).repeat_interleave(dim, 0)}

    @staticmethod
    def table_bytes(n_points: int, n_pairs: int, dim: int) -> int:
        """Bytes of the two float32 tables built for these sizes (checked before building them)."""
        return 4 * (n_points * dim * n_pairs * dim + n_pairs * dim * n_pairs)

    def _on(self, cache: dict, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        key = (device, dtype)
        if key not in cache:
            cache[key] = cache[torch.device("cpu")].to(device=device, dtype=dtype)
        return cache[key]

    def __call__(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``points`` [*B, n_points, dim] -> differences [*B, P, dim] and distances [*B, P]."""
        batch = points.shape[:-2]
        flat = points.reshape(-1, self.n_points * self.dim)
        rel = flat @ self._on(self._diff, points.device, points.dtype)
        dist = ((rel * rel) @ self._on(self._sum, points.device, points.dtype)).sqrt()
        return rel.reshape(*batch, self.n_pairs, self.dim), dist.reshape(*batch, self.n_pairs)


class PairSum(PairDifference):
    """Sums ``x[a_p] + x[b_p]`` for a fixed list of index pairs, as one exact matrix product."""

    def __init__(self, index_a: torch.Tensor, index_b: torch.Tensor, n_points: int, dim: int):
        super().__init__(index_a, index_b, n_points, dim)
        cpu = torch.device("cpu")
        diff = self._diff[cpu].reshape(n_points, dim, self.n_pairs, dim)
        self._diff = {cpu: diff.abs().reshape(n_points * dim, self.n_pairs * dim)}

    def __call__(self, points: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        """``points`` [*B, n_points, dim] -> sums [*B, P, dim]."""
        batch = points.shape[:-2]
        flat = points.reshape(-1, self.n_points * self.dim)
        out = flat @ self._on(self._diff, points.device, points.dtype)
        return out.reshape(*batch, self.n_pairs, self.dim)
