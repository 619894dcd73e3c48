"""Geometry shared by the scenario cores: PD double-integrator dynamics and exact pair distances."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["PDDynamics", "PairDifference", "PairSum", "pairwise_distance"]


@dataclass(frozen=True)
class PDDynamics:
    """Double integrator stabilised by ``a = kp (u - p) - kd v`` (paper, Appendix), inside [-1, 1]^dim.

    Integrated with semi-implicit Euler at ``1 / dt`` Hz: ``v += a dt`` then ``p += v dt``. A
    position that leaves the box is clamped to the wall and the velocity component into the wall
    is zeroed (an inelastic wall), so the state never leaves [-1, 1]^dim.
    """

    kp: float = 7.0
    kd: float = 5.0
    dt: float = 0.05
    bound: float = 1.0

    def __post_init__(self) -> None:
        values = (self.kp, self.kd, self.dt, self.bound)
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError(
                f"PDDynamics needs finite kp, kd, dt and bound > 0, got kp={self.kp}, "
                f"kd={self.kd}, dt={self.dt}, bound={self.bound}"
            )

    def __call__(
        self, pos: torch.Tensor, vel: torch.Tensor, ref: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step for position ``pos``, velocity ``vel`` and position reference ``ref`` [..., dim]."""
        acc = self.kp * (ref - pos) - self.kd * vel
        vel = vel + self.dt * acc
        new_pos = pos + self.dt * vel
        clamped = new_pos.clamp(-self.bound, self.bound)
        # zero the velocity where the wall stopped the motion
        vel = torch.where(clamped != new_pos, torch.zeros_like(vel), vel)
        return clamped, vel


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
