"""The PPO-clip surrogate and the advantage standardisation shared by the losses."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["STD_FLOOR", "clipped_surrogate", "standardise"]

# Floor of the standard deviation in ``standardise``: a batch whose advantages are (almost)
# all equal is centred, not blown up.
STD_FLOOR = 1e-4


def clipped_surrogate(
    log_prob: Tensor, prev_log_prob: Tensor, advantage: Tensor, clip_epsilon: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """PPO-clip ``-min(rho A, clip(rho, 1 - eps, 1 + eps) A)`` per sample, with diagnostics.

    Returns:
        ``(loss, clipped, kl)``, each of the broadcast shape: the per-sample loss, whether the
        ratio was clipped (float), and the ``k3`` estimator ``(rho - 1) - log rho`` of
        ``KL(pi_old || pi)`` (>= 0, detached).
    """
    log_ratio = log_prob - prev_log_prob
    low, high = (-clip_epsilon).log1p(), clip_epsilon.log1p()
    clipped_log_ratio = log_ratio.clamp(low, high)
    gain = torch.minimum(log_ratio.exp() * advantage, clipped_log_ratio.exp() * advantage)
    with torch.no_grad():
        clipped = (clipped_log_ratio != log_ratio).to(log_ratio.dtype)
        kl = torch.expm1(log_ratio) - log_ratio
    return -gain, clipped, kl


def standardise(x: Tensor, mask: Tensor | None) -> Tensor:
    """``(x - mean) / max(std, STD_FLOOR)`` over all entries (those where ``mask``)."""
    if mask is None:
        mask = torch.ones_like(x, dtype=torch.bool)
    count = mask.sum().clamp_min(1)
    zero = torch.zeros((), dtype=x.dtype, device=x.device)
    mean = torch.where(mask, x, zero).sum() / count
    var = torch.where(mask, (x - mean) ** 2, zero).sum() / count
    return (x - mean) / var.sqrt().clamp_min(STD_FLOOR)
