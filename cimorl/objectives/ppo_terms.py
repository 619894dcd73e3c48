"""The per-sample terms of the multi-objective PPO loss on plain tensors, and their reduction.

:class:`~cimorl.objectives.MultiObjectivePPOLoss` reads and checks the data, then hands tensors
to these functions: the expert's imitation distance (the CIMORL paper's Eq. (12)), the policy
entropy, the critic's distance to its target (the paper's ``J_V``) and the masked mean or sum
over the batch and the agents. Shapes: ``*B`` batch dims, ``N`` agents, ``K`` objectives, ``d``
the action size.
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor
from torch.distributions import Distribution
from torchrl.objectives.utils import distance_loss

__all__ = [
    "IMITATE",
    "REDUCTIONS",
    "CriticLossType",
    "critic_distance",
    "expert_distance",
    "masked_reduce",
    "policy_entropy",
]

CriticLossType = Literal["l2", "l1", "smooth_l1"]
Reduction = Literal["mean", "sum"]
#: the reductions :func:`masked_reduce` accepts
REDUCTIONS = ("mean", "sum")


def masked_reduce(x: Tensor, reduction: Reduction, mask: Tensor | None = None) -> Tensor:
    """The mean or sum of ``x`` over all its entries, or over those where ``mask`` is set.

    With a mask, ``sum = Σ x·m`` and ``mean = Σ x·m / Σ m`` (``m`` the mask as ``x``'s dtype):
    the semantics of TorchRL's loss reduction, so a masked-out entry weighs nothing but a
    non-finite one still propagates, and a mask that selects nothing gives a NaN mean.

    Args:
        x: the per-sample values, e.g. ``[*B, N]``.
        reduction: ``"mean"`` or ``"sum"``.
        mask: optional bool (or 0/1) tensor of ``x``'s shape (a broadcast mask would make the
            mean's count wrong, so it is refused).

    Returns:
        A scalar tensor.

    Examples:
        >>> import torch
        >>> x = torch.tensor([[1.0, 2.0], [3.0, 10.0]])
        >>> mask = torch.tensor([[True, True], [True, False]])
        >>> masked_reduce(x, "mean", mask), masked_reduce(x, "sum", mask)
        (tensor(2.), tensor(6.))
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if mask is None:
        return x.mean() if reduction == "mean" else x.sum()
    if mask.shape != x.shape:
        raise ValueError(
            f"mask must have the shape of the values {list(x.shape)}, got {list(mask.shape)}"
        )
    weight = mask.to(dtype=x.dtype)
    total = (x * weight).sum()
    return total / weight.sum() if reduction == "mean" else total


#: what the expert term imitates: the expert's mean and standard deviation (Eq. (12)), or its
#: mean only (the policy's σ left to PPO and the entropy bonus)
IMITATE = ("both", "mean")


def expert_distance(
    expert_loc: Tensor, expert_scale: Tensor, loc: Tensor, scale: Tensor, imitate: str = "both"
) -> Tensor:
    """``||mu* - mu||^2 + ||sigma* - sigma||^2`` ``[*B, N]`` of ``[*B, N, d]`` Gaussian parameters
    (``imitate="mean"``: ``||mu* - mu||^2`` alone).

    The expert's ``mu*``, ``sigma*`` are targets (detached); the gradient reaches the actor's.
    """
    if imitate not in IMITATE:
        raise ValueError(f"imitate must be one of {list(IMITATE)}, got {imitate!r}")
    imitation = distance_loss(expert_loc.detach(), loc, "l2").sum(-1)
    if imitate == "mean":
        return imitation
    return imitation + distance_loss(expert_scale.detach(), scale, "l2").sum(-1)


def policy_entropy(dist: Distribution) -> Tensor:
    """``H(pi)`` per sample, or its one-sample estimate ``-log pi(u)``, ``u ~ pi`` (with the
    reparametrisation trick) for a distribution without a closed form."""
    try:
        return dist.entropy()
    except NotImplementedError:
        return -dist.log_prob(dist.rsample())


def critic_distance(pred: Tensor, target: Tensor, loss_type: CriticLossType) -> Tensor:
    """``Σ_i d(V_i, V_target_i)`` ``[*B, N]``: the distance summed over the ``K`` objectives of
    ``[*B, N, K]`` values."""
    return distance_loss(pred, target, loss_type).sum(-1)
