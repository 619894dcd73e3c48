"""Fixed-step integration of the weight dynamics, Eq. (7) of the paper, and its step-size analysis.

:class:`~cimorl.modules.OpinionDynamicsWeights` integrates Eq. (7) with explicit Euler or RK4
(:func:`integrate_fixed_step`). Freezing the attention matrices, every mode of the ``x1``/``x2``
loop is a damped 2x2 oscillator; :func:`check_step_size` rejects a substep ``dt`` for which one of
them would grow, and :func:`max_stable_dt` gives the largest accepted one. The argument and the
resulting limits are in ``docs/weights.md`` (section 3.3).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Literal

import torch

__all__ = [
    "INTEGRATORS",
    "XI_MAX",
    "Integrator",
    "check_step_size",
    "integrate_fixed_step",
    "max_stable_dt",
]

VectorField = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]

Integrator = Literal["euler", "rk4"]
INTEGRATORS = ("euler", "rk4")

# Upper bound on the embedding: the encoder min-max normalises Xi into [0, 1] (Sec. IV-A); the
# weight predictor clamps into [0, XI_MAX] so that the step-size check holds for any input.
XI_MAX = 1.0
# A mode may keep its amplitude (|R| = 1, the undamped limit) up to float rounding.
AMPLIFICATION_TOL = 1e-9
# Points per axis of the (frequency, damping) grid swept by the check.
_GRID_POINTS = 129
# max_stable_dt bisects on (0, _DT_SEARCH_MAX) this many times (relative accuracy ~1e-4 at 0.28).
_DT_SEARCH_MAX = 10.0
_BISECTIONS = 30


def integrate_fixed_step(
    f: VectorField,
    x1: torch.Tensor,
    x2: torch.Tensor,
    *,
    dt: float,
    substeps: int,
    integrator: Integrator,
    bound: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``substeps`` explicit steps of size ``dt`` of ``(x1, x2)' = f(x1, x2)``.

    ``x2`` is projected onto ``[-bound, bound]`` after every substep (Lemma 3 by construction:
    docs/weights.md, D4).

    Args:
        f: the vector field, ``(x1, x2) -> (dx1, dx2)``.
        x1: ``[*B, N, K]``.
        x2: ``[*B, N, K]``.
        dt: substep size.
        substeps: number of substeps.
        integrator: ``"euler"`` (explicit Euler) or ``"rk4"`` (classic Runge–Kutta).
        bound: ``[K]`` half-width of the box of ``x2``.

    Returns:
        The new ``(x1, x2)``.

    Examples:
        >>> import torch
        >>> decay = lambda y1, y2: (-y1, -y2)
        >>> one = torch.ones(1)
        >>> x1, x2 = integrate_fixed_step(decay, one, one, dt=0.1, substeps=10, integrator="rk4",
        ...                               bound=10 * one)
        >>> round(float(x1), 5), round(float(torch.exp(-one)), 5)
        (0.36788, 0.36788)
    """
    h = dt
    for _ in range(substeps):
        if integrator == "euler":
            d1, d2 = f(x1, x2)
            x1, x2 = x1 + h * d1, x2 + h * d2
        else:
            a1, a2 = f(x1, x2)
            b1, b2 = f(x1 + h / 2 * a1, x2 + h / 2 * a2)
            c1, c2 = f(x1 + h / 2 * b1, x2 + h / 2 * b2)
            e1, e2 = f(x1 + h * c1, x2 + h * c2)
            x1 = x1 + h / 6 * (a1 + 2 * b1 + 2 * c1 + e1)
            x2 = x2 + h / 6 * (a2 + 2 * b2 + 2 * c2 + e2)
        x2 = torch.maximum(torch.minimum(x2, bound), -bound)
    return x1, x2


def _stability_function(z: torch.Tensor, integrator: str) -> torch.Tensor:
    """Amplification factor R(z) of one explicit step on the test equation x' = lambda x, z = h lambda."""
    if integrator == "euler":
        return 1 + z
    return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24


@functools.lru_cache(maxsize=256)
def _max_modal_amplification(
    dt: float, integrator: str, gain_max: float, tau_max: float, tau_min: float
) -> float:
    """Largest |R(dt * lambda)| over the frozen-attention modal family of the x1/x2 loop.

    With the attention matrices frozen, every mode of Eq. (7) reduces to the 2x2 block
    ``[[0, -w], [w, -c]]`` with ``w = W_B mu`` (``mu`` an eigenvalue of ``I - So_Xi``, ``|mu| <= 2``)
    and ``c = tau + Xi + W_A nu`` (``nu`` the same for ``I - So_x``). Its eigenvalues are the roots
    of ``lambda^2 + c lambda + w^2``; we sweep ``w in [0, 2 gain_max]`` and
    ``c in [tau_min, tau_max + XI_MAX + 2 gain_max]`` (docs/weights.md, "Stability").
    """
    omega = torch.linspace(0.0, 2.0 * gain_max, _GRID_POINTS, dtype=torch.float64)
    damp = torch.linspace(
        tau_min, tau_max + XI_MAX + 2.0 * gain_max, _GRID_POINTS, dtype=torch.float64
    )
    w, c = torch.meshgrid(omega, damp, indexing="ij")
    disc = torch.sqrt((c**2 - 4 * w**2).to(torch.complex128))
    amp = torch.zeros((), dtype=torch.float64)
    for sign in (1.0, -1.0):
        lam = (-c + sign * disc) / 2
        amp = torch.maximum(amp, _stability_function(dt * lam, integrator).abs().max())
    return float(amp)


def max_stable_dt(
    integrator: Integrator = "rk4",
    *,
    gain_max: float = 4.0,
    tau_max: float = 1.0,
    tau_min: float = 0.05,
) -> float:
    """Largest substep ``dt`` that the construction-time check of ``OpinionDynamicsWeights`` accepts.

    Found by bisection on the modal amplification factor (docs/weights.md, "Stability").

    Args:
        integrator: ``"euler"`` or ``"rk4"``.
        gain_max: upper bound of the diagonal gains ``W_A`` and ``W_B``.
        tau_max: upper bound of the damping bias ``tau``.
        tau_min: lower bound of the damping bias ``tau``.

    Returns:
        The largest stable substep (to about 1e-4 relative accuracy).

    Examples:
        >>> from cimorl.modules.ode_stability import max_stable_dt
        >>> round(max_stable_dt("rk4"), 3) >= 0.1
        True
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    lo, hi = 0.0, _DT_SEARCH_MAX
    for _ in range(_BISECTIONS):
        mid = (lo + hi) / 2
        amp = _max_modal_amplification(mid, integrator, gain_max, tau_max, tau_min)
        if amp <= 1 + AMPLIFICATION_TOL:
            lo = mid
        else:
            hi = mid
    return lo


def check_step_size(
    dt: float, integrator: Integrator, *, gain_max: float, tau_min: float, tau_max: float
) -> None:
    """Raise ``ValueError`` if a mode of the ``x1``/``x2`` loop would grow over one substep ``dt``.

    The message gives the largest accepted ``dt`` (:func:`max_stable_dt`).

    Examples:
        >>> bounds = dict(gain_max=4.0, tau_min=0.05, tau_max=1.0)
        >>> check_step_size(0.25, "rk4", **bounds)  # the default: accepted
        >>> check_step_size(0.5, "rk4", **bounds)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: dt=0.5 is too large for integrator='rk4' ...
    """
    amp = _max_modal_amplification(dt, integrator, gain_max, tau_max, tau_min)
    if amp > 1 + AMPLIFICATION_TOL:
        best = max_stable_dt(integrator, gain_max=gain_max, tau_max=tau_max, tau_min=tau_min)
        raise ValueError(
            f"dt={dt} is too large for integrator={integrator!r} with gain_max={gain_max}, "
            f"tau in ({tau_min}, {tau_max}): a mode of the x1/x2 loop would grow by "
            f"{amp:.4g} per substep. Use dt <= {best:.4g} (and more substeps) or lower "
            "gain_max" + (", or integrator='rk4'." if integrator == "euler" else ".")
        )
