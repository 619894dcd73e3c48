"""Masked cosine attention of the weight dynamics, Eq. (7) of the paper (``So_Xi`` and ``So_x``).

Pure tensor functions on ``[*B, N, K]`` agent states and ``[*B, N, N]`` bool neighbourhoods (the
adjacency ``S`` with self-loops). Entry ``(i, j)`` of every matrix reads only agents ``i`` and
``j``, and non-neighbours get exactly zero weight: the decentralisation the paper's proof needs
(docs/weights.md, section 5).
"""

from __future__ import annotations

import torch

__all__ = ["additive_mask", "cosine_attention", "cosine_gram", "masked_row_softmax", "unit"]


def unit(x: torch.Tensor, eps: float) -> torch.Tensor:
    """``x / sqrt(|x|^2 + eps^2)`` over the last dim: a smoothed unit vector, 0 at ``x = 0``."""
    return x / torch.sqrt(x.pow(2).sum(-1, keepdim=True) + eps * eps)


def cosine_gram(x: torch.Tensor, eps: float) -> torch.Tensor:
    """Pairwise cosine similarity ``x_i . x_j / (|x_i| |x_j|)``, 0 at zero vectors: ``[*B, N, N]``.

    The norm is smoothed, ``sqrt(|x|^2 + eps^2)``, so the value and its gradient stay finite at
    ``x = 0`` (where the similarity is 0). Entry ``(i, j)`` only reads ``x_i`` and ``x_j``.

    Examples:
        >>> import torch
        >>> cosine_gram(torch.tensor([[1.0, 0.0], [2.0, 0.0], [0.0, 0.0]]), 1e-4).round(decimals=3)
        tensor([[1., 1., 0.],
                [1., 1., 0.],
                [0., 0., 0.]])
    """
    u = unit(x, eps)  # [*B, N, K]
    return u @ u.transpose(-1, -2)  # [*B, N, N]


def additive_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Additive mask ``[*B, N, N]``: 0 where ``mask[i, j]`` (neighbours and self), ``-inf`` elsewhere."""
    return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(
        ~mask, float("-inf")
    )


def masked_row_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``S o softmax_rows(logits)`` with the softmax taken over the neighbours ``j`` (``mask[i, j]``).

    Non-neighbour logits are replaced by ``-inf`` before the softmax, so they have no influence at
    all (not even through the row maximum); rows sum to 1 over ``S`` (self-loops are in ``mask``).

    Examples:
        >>> import torch
        >>> mask = torch.tensor([[True, True, False], [True, True, True], [False, True, True]])
        >>> masked_row_softmax(torch.zeros(3, 3), mask)
        tensor([[0.5000, 0.5000, 0.0000],
                [0.3333, 0.3333, 0.3333],
                [0.0000, 0.5000, 0.5000]])
    """
    return logits.masked_fill(~mask, float("-inf")).softmax(dim=-1)


def cosine_attention(
    x: torch.Tensor, sharpness: torch.Tensor, log_mask: torch.Tensor, eps: float
) -> torch.Tensor:
    """``S o softmax_rows(sharpness * cos(x_i, x_j))`` ``[*B, N, N]``, fused for speed.

    Same maths as ``masked_row_softmax(sharpness * cosine_gram(x), mask)``: the sharpness scales
    the ``[*B, N, K]`` unit vectors and one ``baddbmm`` adds ``log_mask`` (:func:`additive_mask`)
    to the Gram matrix, so non-neighbours get exactly zero weight whatever their (finite) state.
    """
    u = unit(x, eps)  # [*B, N, K]
    n, k = u.shape[-2:]
    flat = u.reshape(-1, n, k)
    logits = torch.baddbmm(
        log_mask.reshape(-1, n, n), flat * sharpness, flat.transpose(-1, -2)
    )  # [prod(B), N, N]
    return logits.softmax(dim=-1).reshape(log_mask.shape)
