"""Scalarisations of vector returns: augmented Tchebycheff, normalised deviation, linear sum.

Conventions (all functions, CIMORL paper Sec. III and Sec. IV-B):

* The last dim is the objective dim ``K``; ``weights`` lie on the simplex along it.
* With ``agents=False`` (default) every ``[..., K]`` row is one objective vector and the result has
  the leading shape ``[...]``. With ``agents=True`` the second-to-last dim is the agent dim ``N``
  (batch dims, then agents, then features: docs/architecture.md), inputs are ``[*B, N, K]`` and
  the result ``[*B]`` aggregates the team the way the paper does.
* Leading dims broadcast (``torch.broadcast_shapes``); the objective dims must be equal, and a
  mismatch raises a ``ValueError`` that names both shapes.
* Returns ``J`` are **maximised** and the Tchebycheff utility ``U`` is a quantity to **maximise**;
  the normalised deviation ``L`` is a quantity to **minimise** (0 at the utopia).
"""

from __future__ import annotations

from typing import Literal

import torch

__all__ = [
    "deviation_scale",
    "linear_scalarisation",
    "normalised_deviation",
    "objective_deviation",
    "tchebycheff_scalarisation",
    "worst_objective",
]

DeviationReduction = Literal["sum_max", "max_sum"]
DeviationNormalisation = Literal["range", "paper"]


def _check_pair(
    name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor, agents: bool
) -> torch.Size:
    """Check that ``a`` and ``b`` share ``K`` (and have an agent dim if asked); return the broadcast shape."""
    min_dim = 2 if agents else 1
    for name, t in ((name_a, a), (name_b, b)):
        if t.dim() < min_dim:
            want = "[*B, N, K] (agents=True)" if agents else "[*B, K]"
            raise ValueError(f"{name} must have shape {want}, got {name} of shape {tuple(t.shape)}")
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(
            f"{name_a} and {name_b} must share the objective dim K (the last dim), got "
            f"{name_a} of shape {tuple(a.shape)} and {name_b} of shape {tuple(b.shape)}"
        )
    try:
        return torch.broadcast_shapes(a.shape, b.shape)
    except RuntimeError as err:
        raise ValueError(
            f"{name_a} of shape {tuple(a.shape)} and {name_b} of shape {tuple(b.shape)} do not "
            "broadcast"
        ) from err


def tchebycheff_scalarisation(
    weights: torch.Tensor,
    returns: torch.Tensor,
    *,
    rho: float = 0.01,
    agents: bool = False,
    reference: torch.Tensor | None = None,
) -> torch.Tensor:
    """Augmented weighted Tchebycheff utility ``U(w, J)``, to be **maximised**.

    Without an agent dim (Eq. (3))::

        U(w, J) = min_i w_i J_i + rho * sum_i J_i

    and for a team with per-agent weights ``w_ji`` and returns ``J_ji`` (Eq. (4), ``j``
    over agents, ``i`` over objectives)::

        U(w, J) = min_i sum_j w_ji J_ji + rho * sum_i sum_j J_ji

    As in the paper, the returns are measured from a lower bound of 0 (Sec. III assumes
    ``J >= 0``): with a positive ``w_i``, ``w_i J_i`` shrinks as ``J_i`` shrinks, so the ``min`` picks
    the objective that lags most relative to its weight. For returns that can be negative pass a
    ``reference`` point ``z`` (a nadir, or any lower bound); the utility is then computed on
    ``J - z``. With ``rho > 0`` a dominated point always has a strictly smaller utility than the
    point dominating it, so the maximiser over a finite set is Pareto optimal (not just weakly).

    Args:
        weights: ``[..., K]`` (or ``[*B, N, K]`` with ``agents=True``), on the simplex.
        returns: same shape as ``weights`` up to broadcasting; the vector returns ``J``.
        rho: augmentation coefficient, ``>= 0`` (0 gives the plain Tchebycheff scalarisation).
        agents: whether dim -2 is the agent dim, summed inside the ``min`` (Eq. (4)).
        reference: optional lower bound ``z``, ``[K]`` or broadcastable to ``returns`` minus the
            agent dim; the utility is computed on ``J - z``.

    Returns:
        ``[...]`` (``[*B]`` with ``agents=True``): the utility of each objective vector (or team).

    Examples:
        >>> import torch
        >>> w = torch.tensor([0.5, 0.5])
        >>> J = torch.tensor([[1.0, 0.0], [0.4, 0.4]])  # [2, K=2]
        >>> tchebycheff_scalarisation(w, J, rho=0.0)
        tensor([0.0000, 0.2000])
    """
    if rho < 0:
        raise ValueError(f"rho must be >= 0, got rho={rho}")
    _check_pair("weights", weights, "returns", returns, agents)
    if reference is not None:
        returns = returns - _align_objective_vector("reference", reference, returns, agents)
    weighted = weights * returns  # [..., (N,) K]
    total = returns.expand(torch.broadcast_shapes(weights.shape, returns.shape))
    if agents:
        weighted = weighted.sum(-2)  # [*B, K]: sum_j w_ji J_ji
        total = total.sum(-2)  # [*B, K]
    return weighted.amin(-1) + rho * total.sum(-1)


def linear_scalarisation(
    weights: torch.Tensor, returns: torch.Tensor, *, agents: bool = False
) -> torch.Tensor:
    """Linear (weighted-sum) utility ``sum_i w_i J_i``, to be **maximised**.

    With ``agents=True`` the agents are summed too: ``sum_j sum_i w_ji J_ji``. This is the
    scalarisation of the MOMAPPO baseline; it can only select points on the convex hull of a front
    (paper, Sec. III).

    Args:
        weights: ``[..., K]`` (or ``[*B, N, K]`` with ``agents=True``), on the simplex.
        returns: same shape as ``weights`` up to broadcasting.
        agents: whether dim -2 is the agent dim, summed over.

    Returns:
        ``[...]`` (``[*B]`` with ``agents=True``).

    Examples:
        >>> import torch
        >>> linear_scalarisation(torch.tensor([0.25, 0.75]), torch.tensor([4.0, 0.0]))
        tensor(1.)
    """
    _check_pair("weights", weights, "returns", returns, agents)
    out = (weights * returns).sum(-1)
    return out.sum(-1) if agents else out


def _align_objective_vector(
    name: str, vec: torch.Tensor, values: torch.Tensor, agents: bool
) -> torch.Tensor:
    """Check a per-objective vector (utopia, reference) against ``values``; insert the agent dim."""
    if vec.dim() == 0 or vec.shape[-1] != values.shape[-1]:
        raise ValueError(
            f"{name} must end with the objective dim K={values.shape[-1]}, got {name} of shape "
            f"{tuple(vec.shape)} for values of shape {tuple(values.shape)}"
        )
    if agents and vec.dim() > 1:
        vec = vec.unsqueeze(-2)  # [*B, 1, K]: one vector for all agents
    try:
        torch.broadcast_shapes(vec.shape, values.shape)
    except RuntimeError as err:
        raise ValueError(
            f"{name} of shape {tuple(vec.shape)} does not broadcast against values of shape "
            f"{tuple(values.shape)}"
        ) from err
    return vec


def deviation_scale(
    utopia: torch.Tensor,
    nadir: torch.Tensor | None = None,
    *,
    normalisation: DeviationNormalisation = "range",
    eps: float = 1e-6,
) -> torch.Tensor:
    """The per-objective denominator of the deviation: ``v* - z^nad + eps`` or ``|v*| + eps``.

    ``"range"`` (the default) divides by the utopia-nadir range of each objective, so a value
    halfway between the worst and the best seen deviates by 0.5 whatever the objective's scale
    and sign; ``"paper"`` is Eq. (8) as printed, ``|v*_i| + eps``, which is not scale-free and
    blows up when the utopia is ~0 (collision and connectivity rewards are <= 0). Both agree when
    the nadir is 0 and the utopia positive (the paper's "lower bound J = 0" assumption). The same
    scale multiplies each objective's advantage in CIMORL (docs/objectives.md).

    Args:
        utopia: ``[..., K]`` utopia ``v*``.
        nadir: ``[..., K]`` nadir ``z^nad`` (the archive's per-objective minimum); needed by
            ``"range"``.
        normalisation: ``"range"`` or ``"paper"``.
        eps: keeps the denominator away from 0.

    Examples:
        >>> import torch
        >>> deviation_scale(torch.tensor([4.0, 0.0]), torch.tensor([-4.0, -2.0]), eps=0.0)
        tensor([8., 2.])
        >>> deviation_scale(torch.tensor([4.0, 0.0]), normalisation="paper", eps=0.0)
        tensor([4., 0.])
    """
    if normalisation == "paper":
        return utopia.abs() + eps
    if normalisation != "range":
        raise ValueError(f"normalisation must be 'range' or 'paper', got {normalisation!r}")
    if nadir is None:
        raise ValueError(
            "normalisation='range' needs the nadir z^nad (the per-objective minimum of the values "
            "seen, ParetoArchive.nadir): pass nadir=, or normalisation='paper' for Eq. (8)"
        )
    if nadir.shape[-1:] != utopia.shape[-1:]:
        raise ValueError(
            f"nadir of shape {tuple(nadir.shape)} and utopia of shape {tuple(utopia.shape)} "
            "must share the objective dim K"
        )
    return (utopia - nadir).clamp_min(0.0) + eps


def objective_deviation(
    values: torch.Tensor,
    utopia: torch.Tensor,
    nadir: torch.Tensor | None = None,
    *,
    normalisation: DeviationNormalisation = "range",
    eps: float = 1e-6,
) -> torch.Tensor:
    """Per-objective deviation from the utopia, ``[..., K]``, the one used everywhere.

    ``"range"``: ``d_i = (v*_i - V_i)_+ / (v*_i - z^nad_i + eps)``, in ``[0, 1]`` for values
    between the nadir and the utopia; ``"paper"``: ``d_i = |V_i - v*_i| / (|v*_i| + eps)``
    (Eq. (8)). See :func:`deviation_scale`.

    Examples:
        >>> import torch
        >>> objective_deviation(torch.tensor([0.0, -1.0]), torch.tensor([4.0, 0.0]),
        ...                     torch.tensor([-4.0, -2.0]), eps=0.0)
        tensor([0.5000, 0.5000])
    """
    scale = deviation_scale(utopia, nadir, normalisation=normalisation, eps=eps)
    gap = utopia - values
    gap = gap.abs() if normalisation == "paper" else gap.clamp_min(0.0)
    return gap / scale


def _deviation_terms(
    weights: torch.Tensor,
    values: torch.Tensor,
    utopia: torch.Tensor,
    nadir: torch.Tensor | None,
    normalisation: DeviationNormalisation,
    eps: float,
    agents: bool,
) -> torch.Tensor:
    """``w_ji d_ji`` (:func:`objective_deviation`), broadcast ``[..., (N,) K]``."""
    _check_pair("weights", weights, "values", values, agents)
    utopia = _align_objective_vector("utopia", utopia, values, agents)
    if nadir is not None:
        nadir = _align_objective_vector("nadir", nadir, values, agents)
    return weights * objective_deviation(
        values, utopia, nadir, normalisation=normalisation, eps=eps
    )


def normalised_deviation(
    weights: torch.Tensor,
    values: torch.Tensor,
    utopia: torch.Tensor,
    *,
    nadir: torch.Tensor | None = None,
    normalisation: DeviationNormalisation = "range",
    eps: float = 1e-6,
    agents: bool = False,
    reduction: DeviationReduction = "sum_max",
) -> torch.Tensor:
    """Normalised weighted deviation from the utopia ``L_w(V)``, to be **minimised**.

    The minimisation form of the Tchebycheff problem (paper Sec. IV-B, Eq. (8)), which stays
    meaningful for mixed-sign returns because it measures distances to the utopia ``v*``. With
    ``j`` over agents, ``i`` over objectives and ``d_ji`` the deviation of
    :func:`objective_deviation` (range-normalised by default, Eq. (8)'s ``|V - v*| / |v*|`` with
    ``normalisation="paper"``):

    * ``agents=False``: ``L_w(V) = max_i w_i d_i`` per ``[..., K]`` row;
    * ``agents=True, reduction="sum_max"`` (Eq. (8)): ``L_w(V) = sum_j max_i w_ji d_ji``;
    * ``agents=True, reduction="max_sum"`` (Eq. (10), Eq. (9) and the ``j_max`` of Sec. IV-B /
      V): ``V_max = max_i sum_j w_ji d_ji``, the worst weighted objective of the team, which is
      the form consistent with Eq. (4).

    The two team forms coincide for one agent.

    Args:
        weights: ``[..., K]`` (or ``[*B, N, K]`` with ``agents=True``), on the simplex.
        values: same shape as ``weights`` up to broadcasting; the value vectors ``V``.
        utopia: ``[K]`` or ``[..., K]`` (broadcast against ``values`` without its agent dim);
            the utopia ``v*``, one entry per objective.
        nadir: the nadir ``z^nad``, shaped like ``utopia`` (needed by ``"range"``).
        normalisation: ``"range"`` (default) or ``"paper"``, see :func:`deviation_scale`.
        eps: keeps the denominator away from 0 (the paper's ``epsilon = 1e-6``).
        agents: whether dim -2 is the agent dim.
        reduction: ``"sum_max"`` or ``"max_sum"``; only used with ``agents=True``.

    Returns:
        ``[...]`` (``[*B]`` with ``agents=True``), ``>= 0``.

    Examples:
        >>> import torch
        >>> v_star = torch.tensor([2.0, 4.0])
        >>> V = torch.tensor([[1.0, 4.0], [2.0, 0.0]])  # [N=2, K=2]
        >>> w = torch.full((2, 2), 0.5)
        >>> normalised_deviation(w, V, v_star, normalisation="paper", agents=True).round(decimals=4)
        tensor(0.7500)
        >>> normalised_deviation(w, V, v_star, nadir=torch.zeros(2), agents=True, reduction="max_sum")
        tensor(0.5000)
    """
    if reduction not in ("sum_max", "max_sum"):
        raise ValueError(f"reduction must be 'sum_max' or 'max_sum', got reduction={reduction!r}")
    terms = _deviation_terms(weights, values, utopia, nadir, normalisation, eps, agents)
    if not agents:
        return terms.amax(-1)
    if reduction == "sum_max":
        return terms.amax(-1).sum(-1)
    return terms.sum(-2).amax(-1)


def worst_objective(
    weights: torch.Tensor,
    values: torch.Tensor,
    utopia: torch.Tensor,
    *,
    nadir: torch.Tensor | None = None,
    normalisation: DeviationNormalisation = "range",
    eps: float = 1e-6,
    agents: bool = True,
) -> torch.Tensor:
    """Index ``j_max`` of the worst weighted objective (paper Sec. IV-B and Sec. V).

    ``j_max = argmax_i sum_j w_ji d_ji`` with ``j`` over agents and ``d`` the deviation of
    :func:`objective_deviation` (the paper's displayed formula swaps the letters ``i`` and ``j``;
    this is the same quantity). The CIMORL policy and weight losses use the team advantage of
    this objective. Ties go to the lowest index.

    Args:
        weights: ``[*B, N, K]`` (or ``[..., K]`` with ``agents=False``), on the simplex.
        values: same shape as ``weights`` up to broadcasting.
        utopia: ``[K]`` or ``[*B, K]``.
        nadir: shaped like ``utopia`` (needed by ``"range"``).
        normalisation: ``"range"`` (default) or ``"paper"``.
        eps: keeps the denominator away from 0.
        agents: whether dim -2 is the agent dim, summed before the ``argmax``.

    Returns:
        ``[*B]`` (``[...]`` with ``agents=False``) ``torch.long`` indices in ``[0, K)``.

    Examples:
        >>> import torch
        >>> V = torch.tensor([[[1.0, 4.0], [1.0, 3.0]]])  # [B=1, N=2, K=2]
        >>> worst_objective(torch.full((1, 2, 2), 0.5), V, torch.tensor([2.0, 4.0]),
        ...                 nadir=torch.zeros(2))
        tensor([0])
    """
    terms = _deviation_terms(weights, values, utopia, nadir, normalisation, eps, agents)
    if agents:
        terms = terms.sum(-2)
    return terms.argmax(-1)
