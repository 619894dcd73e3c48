"""The learnable parameters of the weight dynamics (paper Eq. (7)), bounded for the step-size check.

:class:`BoundedDynamicsParameters` is the parameter half of
:class:`~cimorl.modules.OpinionDynamicsWeights`: it creates the raw parameters from the initial
constrained values and gives the constrained values back as properties. Why each bound exists is
in ``docs/weights.md`` (departures D1, D2, D6).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PARAMETER_ARGS", "BoundedDynamicsParameters"]

# the constructor arguments of ``OpinionDynamicsWeights`` that ``_init_parameters`` takes
PARAMETER_ARGS = (
    "gain_max",
    "gain_a",
    "gain_b",
    "tau",
    "tau_min",
    "tau_max",
    "input_gain",
    "input_gain_min",
    "bias_xi",
    "sharpness_xi",
    "sharpness_sigma",
    "sharpness_x",
    "sharpness_max",
    "concentration_min",
    "concentration_scale",
    "learn_concentration_scale",
)


def _inv_sigmoid_bounded(value: float, low: float, high: float, name: str) -> float:
    """Raw parameter ``r`` with ``low + (high - low) * sigmoid(r) == value``."""
    if not low < value < high:
        raise ValueError(f"{name} must lie strictly inside ({low}, {high}), got {value}")
    frac = (value - low) / (high - low)
    return math.log(frac) - math.log1p(-frac)


def _inv_softplus(value: float, name: str) -> float:
    """Raw parameter ``r`` with ``softplus(r) == value``."""
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return value + math.log(-math.expm1(-value))


class BoundedDynamicsParameters(nn.Module):
    """Raw parameters (what the optimiser updates) and the constrained values Eq. (7) uses.

    ============================  =========  ==============================================
    value                         shape      constraint
    ============================  =========  ==============================================
    ``gain_a``, ``gain_b``        ``[K]``    ``gain_max * sigmoid(raw)``
    ``tau``                       ``[K]``    ``tau_min + (tau_max - tau_min) sigmoid(raw)``
    ``input_gain`` (``B``)        ``[K]``    ``input_gain_min + softplus(raw)``
    ``bias_xi``                   scalar     none (the parameter itself)
    ``sharpness_xi/sigma/x``      scalar     ``sharpness_max * sigmoid(raw)``
    ``concentration_scale``       scalar     ``softplus(raw)`` (a buffer when not learnt)
    ============================  =========  ==============================================

    A mixin: the owner validates the bounds and calls :meth:`_init_parameters` with the
    arguments named in ``PARAMETER_ARGS``.
    """

    gain_max: float
    tau_min: float
    tau_max: float
    input_gain_min: float
    sharpness_max: float

    def _init_parameters(
        self,
        k: int,
        *,
        gain_max: float,
        gain_a: float,
        gain_b: float,
        tau: float,
        tau_min: float,
        tau_max: float,
        input_gain: float,
        input_gain_min: float,
        bias_xi: float,
        sharpness_xi: float,
        sharpness_sigma: float,
        sharpness_x: float,
        sharpness_max: float,
        concentration_min: float,
        concentration_scale: float | None,
        learn_concentration_scale: bool,
    ) -> None:
        """Store the bounds and register the raw parameters of ``K = k`` objectives."""
        self.gain_max = float(gain_max)
        self.tau_min, self.tau_max = float(tau_min), float(tau_max)
        self.input_gain_min = float(input_gain_min)
        self.sharpness_max = float(sharpness_max)

        def vec(value: float) -> nn.Parameter:
            return nn.Parameter(torch.full((k,), value))

        def scalar(value: float) -> nn.Parameter:
            return nn.Parameter(torch.tensor(value))

        gmax, smax = self.gain_max, self.sharpness_max
        self.gain_a_raw = vec(_inv_sigmoid_bounded(gain_a, 0.0, gmax, "gain_a"))
        self.gain_b_raw = vec(_inv_sigmoid_bounded(gain_b, 0.0, gmax, "gain_b"))
        self.tau_raw = vec(_inv_sigmoid_bounded(tau, self.tau_min, self.tau_max, "tau"))
        self.input_gain_raw = vec(
            _inv_softplus(input_gain - self.input_gain_min, "input_gain - input_gain_min")
        )
        self.bias_xi = scalar(float(bias_xi))
        self.sharpness_xi_raw = scalar(
            _inv_sigmoid_bounded(sharpness_xi, 0.0, smax, "sharpness_xi")
        )
        self.sharpness_sigma_raw = scalar(
            _inv_sigmoid_bounded(sharpness_sigma, 0.0, smax, "sharpness_sigma")
        )
        self.sharpness_x_raw = scalar(_inv_sigmoid_bounded(sharpness_x, 0.0, smax, "sharpness_x"))
        scale = float(k) if concentration_scale is None else float(concentration_scale)
        scale_raw = torch.tensor(_inv_softplus(scale, "concentration_scale"))
        if learn_concentration_scale:
            self.concentration_scale_raw = nn.Parameter(scale_raw)
        else:
            self.register_buffer("concentration_scale_raw", scale_raw)
        self.register_buffer("concentration_min", torch.tensor(float(concentration_min)))

    @property
    def gain_a(self) -> torch.Tensor:
        """Diagonal of ``W_A`` (x2 attention coupling), ``[K]`` in ``(0, gain_max)``."""
        return self.gain_max * torch.sigmoid(self.gain_a_raw)

    @property
    def gain_b(self) -> torch.Tensor:
        """Diagonal of ``W_B`` (x1 integrator coupling), ``[K]`` in ``(0, gain_max)``."""
        return self.gain_max * torch.sigmoid(self.gain_b_raw)

    @property
    def tau(self) -> torch.Tensor:
        """Damping bias ``tau``, ``[K]`` in ``(tau_min, tau_max)``."""
        return self.tau_min + (self.tau_max - self.tau_min) * torch.sigmoid(self.tau_raw)

    @property
    def input_gain(self) -> torch.Tensor:
        """Input gain ``B`` (half-width of the box of ``x2``), ``[K]``, ``>= input_gain_min``."""
        return self.input_gain_min + F.softplus(self.input_gain_raw)

    @property
    def sharpness_xi(self) -> torch.Tensor:
        """``W_Xi``, slope of the similarity sigmoid (scalar)."""
        return self.sharpness_max * torch.sigmoid(self.sharpness_xi_raw)

    @property
    def sharpness_sigma(self) -> torch.Tensor:
        """``W_sigma``, contrast of the ``Xi`` attention (scalar)."""
        return self.sharpness_max * torch.sigmoid(self.sharpness_sigma_raw)

    @property
    def sharpness_x(self) -> torch.Tensor:
        """``W_x``, contrast of the ``x2`` attention (scalar)."""
        return self.sharpness_max * torch.sigmoid(self.sharpness_x_raw)

    @property
    def concentration_scale(self) -> torch.Tensor:
        """Scale of ``softmax(x2)`` in the concentration (scalar, > 0)."""
        return F.softplus(self.concentration_scale_raw)

    def _coefficients(self) -> dict[str, torch.Tensor]:
        """The constrained parameters that the vector field uses, computed once per env step."""
        return {
            "gain_a": self.gain_a,
            "gain_b": self.gain_b,
            "tau": self.tau,
            "bound": self.input_gain,
            "sharpness_x": self.sharpness_x,
        }
