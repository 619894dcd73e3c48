"""``tanh`` as ``2 σ(2x) - 1``: the same function to float rounding, ~2x cheaper on CPUs.

torch's CPU ``tanh`` is a 1-ulp vectorised kernel that costs ~3.4 ns per element on the AVX2
machines we train on, against ~1.0 ns for ``sigmoid`` (docs/benchmarks.md, "Where the time
goes"); the encoders' and heads' activations are ~18 % of a CIMORL update and ~half of a
MOMPPI planning call. :class:`Tanh` computes ``2 σ(2x) - 1`` (absolute error below 3e-7, no
relative accuracy guarantee for ``|x| < 1e-7``) and differentiates as ``tanh``: the backward is
``g (1 - y²)`` from the saved output, one kernel, as ``nn.Tanh``'s.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

__all__ = ["Tanh", "tanh"]

#: inputs with fewer elements take torch's ``tanh``: below this the kernel's speed does not
#: show and an ``autograd.Function`` call costs more than it saves (one env's acting call)
_MIN_ELEMENTS = 4096


def _sigmoid_tanh(x: torch.Tensor) -> torch.Tensor:
    """``2 σ(2x) - 1`` in one new tensor."""
    return (x * 2).sigmoid_().mul_(2).sub_(1)


class _TanhFunction(torch.autograd.Function):
    """``tanh`` through ``sigmoid`` forward, ``tanh``'s own backward from the output."""

    generate_vmap_rule = True  # torch.func transforms (vmap, jacrev) work through it

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return _sigmoid_tanh(x)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[torch.Tensor], output: torch.Tensor) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """``tanh(x)`` to float rounding, the fast way where it pays (large CPU float32 inputs, eager)."""
    if (
        x.numel() < _MIN_ELEMENTS
        or x.device.type != "cpu"
        or x.dtype != torch.float32
        or torch.compiler.is_compiling()  # inductor generates and fuses its own tanh
    ):
        return torch.tanh(x)
    if torch.is_grad_enabled() and x.requires_grad:
        return _TanhFunction.apply(x)
    return _sigmoid_tanh(x)


class Tanh(nn.Tanh):
    """``nn.Tanh`` computed by :func:`tanh` (the encoders' and heads' activation)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh(x)
