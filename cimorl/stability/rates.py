"""Contraction rates and couplings of the two subsystems of Theorem 2, and the small-gain rate.

The weight dynamics (``x2`` of Eq. (7)) in the ∞-norm, the PD agents in the Appendix's metric
``M``, and the rate of the interconnection (``docs/stability.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cimorl.modules import (
    OpinionDynamicsWeights,
)

__all__ = [
    "EPSILON",
    "PDRate",
    "contraction_metric",
    "embedding_coupling",
    "pd_contraction_rate",
    "pd_system_matrix",
    "small_gain_rate",
    "weight_contraction_rate",
    "weight_output_lipschitz",
]

#: cross term of the Appendix's contraction metric ``M`` of the PD agents
EPSILON = 0.05


# ---------------------------------------------------------------------------- weight dynamics
def _check_dynamics(weights: OpinionDynamicsWeights) -> None:
    """Only modes with weight dynamics have a weight subsystem to certify."""
    if weights.mode == "no_sync":
        raise ValueError(
            "mode='no_sync' has no weight dynamics (Ξ is mapped straight to the weights): there is "
            "no weight subsystem for Theorem 2; certify mode 'full' or 'no_clust'"
        )


def weight_contraction_rate(weights: OpinionDynamicsWeights) -> float:
    """Contraction rate of ``x2`` in the ∞-norm (per ODE time unit): ``min_k tau_k``.

    Row i of ``∂ẋ2/∂x2`` for objective k (``x1`` and ``So_x`` held as inputs) has diagonal
    ``-(tau_k + Ξ_ik) - W_A,k (1 - s_ii)`` and off-diagonal ``W_A,k s_ij >= 0`` summing to
    ``W_A,k (1 - s_ii)``, because the attention rows are convex combinations: its ∞-log-norm is
    ``-(tau_k + Ξ_ik) <= -tau_k``. Objectives do not mix (diagonal gains); min–max puts a 0 in
    every row of Ξ, so ``tau`` alone is the rate. The projection onto ``[-B, B]`` is 1-Lipschitz
    coordinate-wise and keeps it.
    """
    _check_dynamics(weights)
    return float(weights.tau.detach().min())


def weight_output_lipschitz(weights: OpinionDynamicsWeights) -> float:
    """Lipschitz constant (2-norms, per agent) of the Dirichlet mean ``w`` w.r.t. ``x2``.

    ``w = (c_min + s softmax(x2 / T)) / (K c_min + s)`` and ``|diag(p) - p pᵀ|_2 <= 1/2``.
    """
    scale = float(weights.concentration_scale.detach())
    total = weights.num_objectives * float(weights.concentration_min) + scale
    return 0.5 * scale / (weights.temperature * total)


def embedding_coupling(
    weights: OpinionDynamicsWeights, *, x1_spread: float, embedding_norm_floor: float
) -> float:
    """``L_G``: Lipschitz constant (∞-norms) of the ``x2`` vector field w.r.t. Ξ (per ODE time unit).

    Two paths: ``(B - x2) ∘ δΞ`` with ``0 <= B - x2 <= 2 B``, and ``W_B (δSo_Ξ) x1``. A row of
    ``So_Ξ`` moves in ℓ1 by at most the largest change of its logits
    ``W_σ sigmoid(W_Ξ (cos - b_Ξ))`` (``sigmoid' <= 1/4``), a cosine by at most
    ``2 sqrt(K) |δΞ|_∞ / embedding_norm_floor``, and ``Σ_j δs_ij (x1_j - x1_i)`` by that times the
    spread of ``x1`` over the agents. ``"no_clust"`` has a constant ``So_Ξ``.

    Args:
        weights: the weight predictor.
        x1_spread: bound of ``max_k (max_i x1_ik - min_i x1_ik)`` (``x1`` is an input here).
        embedding_norm_floor: lower bound of ``|Ξ_i|_2`` (1 for min–max rows, whose maximum is 1;
            ``1/sqrt(K)`` for softmax rows).
    """
    _check_dynamics(weights)
    if x1_spread < 0 or not embedding_norm_floor > 0:
        raise ValueError(
            f"need x1_spread >= 0 and embedding_norm_floor > 0, got {x1_spread} and "
            f"{embedding_norm_floor}"
        )
    direct = 2.0 * float(weights.input_gain.detach().max())
    if weights.mode == "no_clust":
        return direct
    slope = float(weights.sharpness_sigma.detach() * weights.sharpness_xi.detach()) / 4.0
    cosine = 2.0 * math.sqrt(weights.num_objectives) / embedding_norm_floor
    return direct + float(weights.gain_b.detach().max()) * x1_spread * slope * cosine


# ---------------------------------------------------------------------------- PD agents
def pd_system_matrix(kp: float, kd: float, dim: int = 1) -> torch.Tensor:
    """``A = [[0, I], [-kp I, -kd I]]`` ``[2 dim, 2 dim]`` (float64): the PD double integrator, state ``(p, v)``."""
    eye = torch.eye(dim, dtype=torch.float64)
    return torch.cat([torch.cat([0 * eye, eye], 1), torch.cat([-kp * eye, -kd * eye], 1)], 0)


def contraction_metric(
    kp: float, kd: float, epsilon: float = EPSILON, dim: int = 1
) -> torch.Tensor:
    """The Appendix's metric ``M = [[(kp + eps kd) I, eps I], [eps I, I]]`` ``[2 dim, 2 dim]`` (float64)."""
    eye = torch.eye(dim, dtype=torch.float64)
    return torch.cat(
        [
            torch.cat([(kp + epsilon * kd) * eye, epsilon * eye], 1),
            torch.cat([epsilon * eye, eye], 1),
        ],
        0,
    )


@dataclass(frozen=True)
class PDRate:
    """Contraction of the PD agents in the Appendix's metric.

    Attributes:
        paper: ``min(eps kp, kd - eps)``: ``AᵀM + MA <= -2 paper I`` (the Appendix's "rate").
        metric: the rate of ``|δ|_M = sqrt(δᵀ M δ)``: ``AᵀM + MA <= -2 metric M``.
        metric_min_eigenvalue: ``λ_min(M)``, to go from the M-norm to the 2-norm.
    """

    paper: float
    metric: float
    metric_min_eigenvalue: float


def pd_contraction_rate(kp: float, kd: float, epsilon: float = EPSILON) -> PDRate:
    """The PD agents' contraction rates with the Appendix's metric (:class:`PDRate`).

    Examples:
        >>> rate = pd_contraction_rate(7.0, 5.0)
        >>> round(rate.paper, 3), round(rate.metric, 4)
        (0.35, 0.0483)
    """
    if not (kp > 0 and kd > 0):
        raise ValueError(f"need kp > 0 and kd > 0, got kp={kp}, kd={kd}")
    if not 0 < epsilon < kd:
        raise ValueError(f"epsilon must lie in (0, kd={kd}), got {epsilon}")
    a, m = pd_system_matrix(kp, kd), contraction_metric(kp, kd, epsilon)
    chol = torch.linalg.cholesky(m)  # M = L Lᵀ
    inv = torch.linalg.inv(chol)
    sym = inv @ (a.T @ m + m @ a) @ inv.T  # L⁻¹ (AᵀM + MA) L⁻ᵀ
    return PDRate(
        paper=min(epsilon * kp, kd - epsilon),
        metric=-0.5 * float(torch.linalg.eigvalsh(sym).max()),
        metric_min_eigenvalue=float(torch.linalg.eigvalsh(m).min()),
    )


# ---------------------------------------------------------------------------- small gain
def small_gain_rate(
    weight_rate: float, agent_rate: float, agents_to_weights: float, weights_to_agents: float
) -> float:
    """Contraction rate of the loop: ``-max eig [[-λ_w, γ_wz], [γ_zw, -α]]`` (positive iff it contracts).

    The comparison matrix of two contracting subsystems with log-norms ``-λ_w``, ``-α`` and
    cross gains ``γ`` (Russo, di Bernardo, Sontag 2010); for ``λ_w, α > 0`` it is Hurwitz iff
    ``λ_w α > γ_wz γ_zw``, the condition of Theorem 2.
    """
    mean = 0.5 * (weight_rate + agent_rate)
    half_gap = 0.5 * (weight_rate - agent_rate)
    return mean - math.sqrt(half_gap**2 + agents_to_weights * weights_to_agents)
