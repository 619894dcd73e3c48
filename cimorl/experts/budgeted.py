"""An expert on a deadline: the policy acts, the expert replaces its action only when it fits.

In a real-time loop (``cimorl-deploy``, 20 Hz) a planner that misses the control period delays
the setpoint of every vehicle. :class:`BudgetedExpertActor` computes the policy's own action
first (cheap), then runs the expert only if its expected latency (an exponential moving average
of its recent calls, seeded by :meth:`~BudgetedExpertActor.warm_up`) fits in what is left of the
period; otherwise the step keeps the policy's action (a *fallback*). An expert call that took
longer than what was left is an *overrun*. Both are counted and reported through ``on_event``;
``"expert_acted"`` (bool ``[*B, 1]``) says which steps the expert's action was taken. Each
fallback shrinks the estimate by ``forget``, so one slow call (a busy tick, a cold cache) does
not shut the expert out for the rest of the flight: it is tried again once the shrunk estimate
fits, and a call that is still too slow puts the estimate back up (one overrun per retry).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from cimorl.experts.actor import ExpertActor

__all__ = ["BudgetedExpertActor"]


class BudgetedExpertActor(TensorDictModuleBase):
    """``fallback`` then, if it fits the deadline, ``expert``: the action of each step.

    Args:
        expert: the expert that acts (its mean replaces the policy's ``(g, "action")``).
        fallback: the policy, run first on every step; it also writes the ``(g, "weights")``
            the expert plans with (a weight predictor, or fixed weights before it).

    Keyword Args:
        budget_s: seconds per step, counted from the call's entry (the policy's time included).
        time_left: a callable giving the seconds left until the step's deadline (the control
            loop's clock, e.g. ``MAVLinkSwarmEnv.clock.time_left``); exactly one of
            ``budget_s`` / ``time_left``. ``math.inf`` (either) never falls back.
        margin_s: seconds kept free before the deadline (the work between the action and the
            tick, e.g. sending the setpoints).
        smoothing: weight of the newest call in the latency average (``1``: the last call).
        forget: factor applied to the estimate at each fallback, in ``(0, 1]``: an estimate
            ``x`` times what is left is retried after about ``ln(x) / -ln(forget)`` fallbacks
            (0.99: ~70 steps for 2x, 3.5 s at 20 Hz); ``1`` never retries.
        timer: the clock that measures the expert and ``budget_s`` (``time.perf_counter``).
        on_event: called as ``on_event(kind, **detail)`` for each ``"expert_fallback"``
            (``expected``, ``left``) and ``"expert_overrun"`` (``latency``, ``left``), e.g. the
            flight log's event recorder.

    Attributes:
        estimate: the expected latency of one expert call (s); ``None`` before any call.
        calls, fallbacks, overruns: counts of the steps since construction (or
            :meth:`reset_counts`): expert calls, steps that kept the policy's action, expert
            calls that ran past what was left.
        latencies: the seconds of every counted expert call.
    """

    def __init__(
        self,
        expert: ExpertActor,
        fallback: Callable[[TensorDictBase], TensorDictBase],
        *,
        budget_s: float | None = None,
        time_left: Callable[[], float] | None = None,
        margin_s: float = 0.0,
        smoothing: float = 0.25,
        forget: float = 0.99,
        timer: Callable[[], float] = time.perf_counter,
        on_event: Callable[..., Any] | None = None,
    ) -> None:
        super().__init__()
        if (budget_s is None) == (time_left is None):
            raise ValueError(
                "BudgetedExpertActor: give exactly one of budget_s (seconds per step) and "
                f"time_left (the loop's clock), got budget_s={budget_s!r}, time_left={time_left!r}"
            )
        if budget_s is not None and not budget_s > 0.0:
            raise ValueError(f"BudgetedExpertActor: budget_s must be > 0 s, got {budget_s}")
        if not margin_s >= 0.0:
            raise ValueError(f"BudgetedExpertActor: margin_s must be >= 0 s, got {margin_s}")
        if not 0.0 < smoothing <= 1.0:
            raise ValueError(f"BudgetedExpertActor: smoothing must be in (0, 1], got {smoothing}")
        if not 0.0 < forget <= 1.0:
            raise ValueError(f"BudgetedExpertActor: forget must be in (0, 1], got {forget}")
        self.expert, self.fallback = expert, fallback
        self.budget_s = None if budget_s is None else float(budget_s)
        self.time_left = time_left
        self.margin_s, self.smoothing = float(margin_s), float(smoothing)
        self.forget = float(forget)
        self.timer, self.on_event = timer, on_event
        self.in_keys = list(dict.fromkeys([*getattr(fallback, "in_keys", []), *expert.in_keys]))
        actions = [(g, "action") for g in expert.expert.groups]
        self.out_keys = list(
            dict.fromkeys([*getattr(fallback, "out_keys", []), *actions, "expert_acted"])
        )
        self.estimate: float | None = None
        self.reset_counts()

    def reset_counts(self) -> None:
        """Zero ``calls``, ``fallbacks``, ``overruns`` and ``latencies`` (the estimate stays)."""
        self.calls = self.fallbacks = self.overruns = 0
        self.latencies: list[float] = []

    def counts(self) -> dict[str, Any]:
        """``calls``, ``fallbacks``, ``overruns``, the estimate and latency p50 / max (s)."""
        lat = torch.tensor(self.latencies, dtype=torch.float64)
        return {
            "calls": self.calls,
            "fallbacks": self.fallbacks,
            "overruns": self.overruns,
            "estimate_s": self.estimate,
            "latency_p50_s": float(lat.median()) if lat.numel() else None,
            "latency_max_s": float(lat.max()) if lat.numel() else None,
        }

    def _left(self, entered: float) -> float:
        """Seconds left for the expert now, the margin kept."""
        if self.time_left is not None:
            left = float(self.time_left())
        else:
            left = self.budget_s - (self.timer() - entered)
        return left - self.margin_s

    def _timed_expert(self, tensordict: TensorDictBase) -> float:
        """The expert's actions into ``tensordict``; its latency (s) updates the estimate.

        Only ``(g, "action")`` is written, so every step carries the same keys (a rollout
        stacks them) whichever acted."""
        start = self.timer()
        planned = self.expert(tensordict.select(*self.expert.in_keys, strict=False))
        for g in self.expert.expert.groups:
            tensordict.set((g, "action"), planned.get((g, "action")))
        latency = self.timer() - start
        a = self.smoothing
        self.estimate = latency if self.estimate is None else (1 - a) * self.estimate + a * latency
        return latency

    @torch.no_grad()
    def warm_up(self, tensordict: TensorDictBase, calls: int = 2) -> TensorDictBase:
        """Run the policy and ``calls`` expert calls on ``tensordict``, uncounted; the last call's
        latency seeds the estimate (the first pays one-time costs: allocation, caches).
        ``calls=0`` warms the policy only and keeps the estimate."""
        if calls < 0:
            raise ValueError(f"BudgetedExpertActor.warm_up: calls must be >= 0, got {calls}")
        tensordict = self.fallback(tensordict)
        for _ in range(calls):
            self.estimate = None
            self._timed_expert(tensordict.clone())
        return tensordict

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        entered = self.timer()
        tensordict = self.fallback(tensordict)
        left = self._left(entered)
        acted = self.estimate is None or self.estimate <= left
        tensordict.set("expert_acted", torch.full((*tensordict.batch_size, 1), acted))
        if not acted:
            self.fallbacks += 1
            self._report("expert_fallback", expected=self.estimate, left=left)
            self.estimate *= self.forget  # tried again once the shrunk estimate fits
            return tensordict
        latency = self._timed_expert(tensordict)
        self.calls += 1
        self.latencies.append(latency)
        if latency > left:
            self.overruns += 1
            self._report("expert_overrun", latency=latency, left=left)
        return tensordict

    def _report(self, kind: str, **detail: float) -> None:
        if self.on_event is not None:
            rounded = {k: (round(v, 5) if math.isfinite(v) else v) for k, v in detail.items()}
            self.on_event(kind, **rounded)
