"""Dominance on sets of objective vectors (maximised), crowding distance, and points of the simplex.

``a`` dominates ``b`` iff ``a >= b`` in every objective and ``a > b`` in at least one (the paper's
Definition, Dominated solution). Batched: one ``[..., P, P]`` comparison per objective, one sort
per objective; the only Python loops run over the ``K`` objectives.
"""

from __future__ import annotations

import torch

__all__ = ["crowding_distance", "non_dominated", "uniform_simplex"]


def uniform_simplex(
    n: int,
    k: int,
    generator: torch.Generator | None = None,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``n`` points drawn uniformly on the ``(k - 1)``-simplex, i.e. from Dirichlet(1, ..., 1).

    Sampled as normalised i.i.d. Exponential(1) variables, from ``generator`` (a CPU
    ``torch.Generator``), so a seeded generator gives the same set on every device.

    Args:
        n: number of points.
        k: number of objectives (simplex dimension + 1), ``>= 1``.
        generator: CPU generator; ``None`` uses torch's global one.
        dtype: floating dtype of the result.
        device: device of the result.

    Returns:
        ``[n, k]``, non-negative rows that sum to 1.

    Examples:
        >>> import torch
        >>> w = uniform_simplex(500, 3, torch.Generator().manual_seed(0))
        >>> w.shape, bool(torch.allclose(w.sum(-1), torch.ones(500)))
        (torch.Size([500, 3]), True)
    """
    if n < 0 or k < 1:
        raise ValueError(f"uniform_simplex needs n >= 0 and k >= 1, got n={n}, k={k}")
    u = torch.rand(n, k, generator=generator, dtype=torch.float64)  # [n, k] in [0, 1)
    e = -torch.log1p(-u)  # Exponential(1), finite since 1 - u is in (0, 1]
    w = e / e.sum(-1, keepdim=True).clamp_min(torch.finfo(torch.float64).tiny)
    return w.to(dtype=dtype, device=device)


def _dominance(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairwise ``ge[..., a, b] = all_k p_a >= p_b`` and ``gt[..., a, b] = any_k p_a > p_b``.

    One ``[..., P, P]`` comparison per objective (a loop over ``K`` only), which keeps memory at
    ``P^2`` booleans instead of ``P^2 K``.
    """
    p = points.shape[-2]
    ge = torch.ones(*points.shape[:-2], p, p, dtype=torch.bool, device=points.device)
    gt = torch.zeros_like(ge)
    for k in range(points.shape[-1]):
        col = points[..., k]
        a, b = col.unsqueeze(-1), col.unsqueeze(-2)  # [..., P, 1], [..., 1, P]
        ge &= a >= b
        gt |= a > b
    return ge, gt


def non_dominated(
    points: torch.Tensor, mask: torch.Tensor | None = None, *, unique: bool = False
) -> torch.Tensor:
    """Mask of the points that no other point dominates (maximisation).

    ``a`` dominates ``b`` iff ``a >= b`` in every objective and ``a > b`` in one (the paper's
    Definition). Equal points do not dominate each other, so by default every copy of a
    non-dominated point is kept; with ``unique=True`` only the first copy (lowest index) is.

    Args:
        points: ``[..., P, K]`` objective vectors, batched over the leading dims.
        mask: optional ``[..., P]`` bool; ``False`` entries (padding) neither count as
            dominating nor are returned as non-dominated.
        unique: keep one copy of equal points.

    Returns:
        ``[..., P]`` bool.

    Examples:
        >>> import torch
        >>> non_dominated(torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.4, 0.4]]))
        tensor([ True,  True,  True, False])
    """
    if points.dim() < 2:
        raise ValueError(
            f"points must have shape [..., P, K], got points of shape {tuple(points.shape)}"
        )
    if mask is not None and mask.shape != points.shape[:-1]:
        raise ValueError(
            f"mask must have shape points.shape[:-1], got mask of shape {tuple(mask.shape)} and "
            f"points of shape {tuple(points.shape)}"
        )
    ge, gt = _dominance(points)  # [..., P, P]
    beaten = ge & gt  # beaten[a, b]: a dominates b
    if unique:
        p = points.shape[-2]
        idx = torch.arange(p, device=points.device)
        earlier = idx.unsqueeze(-1) < idx.unsqueeze(-2)  # [P, P]: a before b
        beaten = beaten | (ge & ~gt & earlier)  # an earlier equal copy also removes b
    if mask is not None:
        beaten = beaten & mask.unsqueeze(-1)  # only real points dominate
    keep = ~beaten.any(-2)
    return keep if mask is None else keep & mask


def crowding_distance(points: torch.Tensor) -> torch.Tensor:
    """NSGA-II crowding distance of each point of a set (Deb et al., 2002).

    For each objective the points are sorted; an interior point gets the gap between its two
    neighbours divided by the objective's range, the two extremes get ``inf``; the result is the
    sum over objectives. Computed with one sort per objective over all points at once.

    Args:
        points: ``[P, K]``.

    Returns:
        ``[P]``, ``>= 0``, ``inf`` for the points that are extreme in some objective.

    Examples:
        >>> import torch
        >>> crowding_distance(torch.tensor([[0.0, 1.0], [0.4, 0.6], [0.5, 0.5], [1.0, 0.0]]))
        tensor([   inf, 1.0000, 1.2000,    inf])
    """
    if points.dim() != 2:
        raise ValueError(
            f"points must have shape [P, K], got points of shape {tuple(points.shape)}"
        )
    p = points.shape[0]
    if p <= 2:
        return torch.full((p,), float("inf"), dtype=points.dtype, device=points.device)
    sorted_vals, order = points.sort(dim=0, stable=True)  # [P, K]
    span = (sorted_vals[-1] - sorted_vals[0]).clamp_min(torch.finfo(points.dtype).tiny)  # [K]
    gaps = torch.empty_like(sorted_vals)
    gaps[1:-1] = (sorted_vals[2:] - sorted_vals[:-2]) / span
    gaps[0] = float("inf")
    gaps[-1] = float("inf")
    dist = torch.zeros_like(points).scatter_(0, order, gaps)  # back to point order, [P, K]
    return dist.sum(-1)
