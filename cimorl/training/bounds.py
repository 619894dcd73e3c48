"""Per-objective normalisation bounds of a scenario's returns: what the metrics are measured on.

Raw returns of different objectives live on scales a hundred times apart (deliveries ~10 per
episode, collision penalties up to thousands) and a reference point at the worst possible return
made the hypervolume move 1 % for 5x fewer collisions. Every metric is therefore computed on
returns normalised per objective between

* ``low``: the return of the **uniform-random policy** (a reference a user can reproduce:
  :class:`~cimorl.training.rollouts.UniformRandomPolicy` from the evaluation's initial states,
  with a fixed seed), and
* ``high``: the scenario's **analytic upper bound** (:meth:`Scenario.return_upper_bound`: 0 for
  collision and connectivity, every deliverable unit for the deliveries), else the per-step
  reward bound times the episode length, else ``low + 1`` (then the unit is one raw unit;
  where the random policy already reaches ``high``, ``low = high - 1`` instead),

so 0 means "as good as acting at random" and 1 the upper bound (which no policy reaches: it
counts every deliverable unit as delivered after a straight flight). Both are computed once per
run, from fixed seeds, written beside the run (``bounds.json``) and into the metrics. Beside them,
the scenario's scripted controller (:meth:`Scenario.scripted_policy`) is rolled out from the same
starts: ``scripted`` is the level a learned policy must beat (normalised, ``scripted_normalised``).
The same bounds in discounted units (``sum_t gamma^t r_t``, the critic's) normalise the critic's
front; its ``high`` is the undiscounted bound, still an upper bound.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase

from cimorl._utils import scenario_of
from cimorl.training.envs import EnvFactory
from cimorl.training.rollouts import UniformRandomPolicy, evaluate_fixed_weights, same_start

__all__ = ["ReturnBounds", "compute_bounds", "scripted_policy"]

#: the span given to an objective whose bounds coincide (nothing to learn there)
_MIN_SPAN = 1e-6


@dataclass
class ReturnBounds:
    """Per-objective ``low`` and ``high`` of the team return, raw and discounted.

    Attributes:
        low: ``[K]`` uniform-random policy's return.
        high: ``[K]`` the upper bound of the return (see ``sources``; no policy reaches it).
        low_discounted: ``[K]`` the random policy's discounted return.
        high_discounted: ``[K]`` the discounted upper bound (the undiscounted one).
        gamma: the discount of the ``*_discounted`` bounds.
        sources: where each ``high`` comes from: ``"analytic"``, ``"reward bound"`` or
            ``"low + 1"``; ``", reached at random: low = high - 1"`` is appended where the random
            policy already reaches the upper bound (then ``low`` is one raw unit below it).
        scripted: ``[K]`` the scripted controller's return from the same starts (``None``: the
            scenario has no scripted controller).
        scripted_discounted: ``[K]`` its discounted return.
    """

    low: np.ndarray
    high: np.ndarray
    low_discounted: np.ndarray
    high_discounted: np.ndarray
    gamma: float
    sources: list[str] = field(default_factory=list)
    scripted: np.ndarray | None = None
    scripted_discounted: np.ndarray | None = None

    def normalise(self, returns: Any, *, discounted: bool = False) -> np.ndarray:
        """``(returns - low) / (high - low)`` per objective, ``[..., K]`` float64."""
        low, high = (
            (self.low_discounted, self.high_discounted) if discounted else (self.low, self.high)
        )
        return (np.asarray(returns, dtype=np.float64) - low) / (high - low)

    def pair(self, *, discounted: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` for :func:`~cimorl.metrics.pareto_metrics`' ``normalisation``."""
        if discounted:
            return self.low_discounted, self.high_discounted
        return self.low, self.high

    def scripted_normalised(self) -> np.ndarray | None:
        """The scripted controller's return in normalised units, ``[K]`` (``None``: none)."""
        return None if self.scripted is None else self.normalise(self.scripted)

    def to_dict(self) -> dict[str, Any]:
        out = {
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "low_discounted": self.low_discounted.tolist(),
            "high_discounted": self.high_discounted.tolist(),
            "gamma": self.gamma,
            "sources": list(self.sources),
            "reference_policy": "uniform random actions in the action box",
            "low_is": "the uniform-random policy's return: 0 on the normalised scale",
            "high_is": "the upper bound of the return (no policy reaches it): 1 on the normalised scale",
        }
        if self.scripted is not None:
            out["scripted"] = self.scripted.tolist()
            out["scripted_discounted"] = self.scripted_discounted.tolist()
            out["scripted_normalised"] = self.scripted_normalised().tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReturnBounds:
        arrays = {
            k: np.asarray(data[k], dtype=np.float64)
            for k in ("low", "high", "low_discounted", "high_discounted")
        }
        scripted = {
            k: np.asarray(data[k], dtype=np.float64) if k in data else None
            for k in ("scripted", "scripted_discounted")
        }
        return cls(
            **arrays,
            gamma=float(data["gamma"]),
            sources=list(data.get("sources", [])),
            **scripted,
        )


def _upper(env: EnvBase, max_steps: int, episodes: int) -> tuple[np.ndarray | None, str]:
    """The analytic bound averaged over the evaluation starts, else the reward bound x steps."""
    scenario = scenario_of(env)
    if scenario is None:
        return None, "low + 1"
    td = same_start(env, env.reset(), episodes)  # env i starts where evaluation env i does
    bound = scenario.return_upper_bound(td["state"], max_steps)
    if bound is not None:
        return bound[:episodes].double().mean(0).cpu().numpy(), "analytic"
    high = np.asarray(scenario.reward_bounds()[1], dtype=np.float64) * max_steps
    return (high, "reward bound") if np.isfinite(high).all() else (None, "low + 1")


@torch.no_grad()
def compute_bounds(
    make_env: EnvFactory,
    *,
    max_steps: int,
    seed: int,
    episodes: int,
    gamma: float,
    copies: int = 1,
    policy_seed: int = 0,
    scripted: bool = True,
) -> ReturnBounds:
    """The bounds of a scenario from its evaluation starts (``seed``, ``episodes``).

    Args:
        make_env: ``(num_envs, seed) -> env``.
        max_steps: episode length.
        seed: the evaluation's env seed (the random policy starts where every evaluation does).
        episodes: the evaluation's initial states.
        gamma: the discount of the discounted bounds.
        copies: episodes of the random policy per initial state (the evaluation's number of
            weights: the same ``copies * episodes`` envs, hence the very same starts).
        policy_seed: seed of the random policy's generator.
        scripted: also roll out the scenario's scripted controller from the same starts (the
            ``scripted`` level; skipped for scenarios without one).
    """
    n = copies * episodes
    probe = make_env(n, seed)
    probe.set_seed(seed)
    policy = UniformRandomPolicy(probe.full_action_spec, seed=policy_seed)
    k = next(iter(probe.full_reward_spec.values(True, True))).shape[-1]

    def returns(actor) -> tuple[np.ndarray, np.ndarray]:
        """``actor``'s team returns ``[K]``, raw and discounted, from the evaluation's starts."""
        out = evaluate_fixed_weights(
            lambda m: make_env(m, seed),
            actor,
            torch.full((copies, k), 1.0 / k),  # the same copies x episodes envs: the same starts
            max_steps,
            seed,
            episodes=episodes,
            gamma=gamma,
        )
        return tuple(
            out[key].double().mean(0).cpu().numpy() for key in ("returns", "returns_discounted")
        )

    low, low_d = returns(policy)
    script = scripted_policy(probe) if scripted else None
    scripted_returns: dict[str, np.ndarray | None] = {"scripted": None, "scripted_discounted": None}
    if script is not None:  # the script ignores the weights
        scripted_returns = dict(
            zip(("scripted", "scripted_discounted"), returns(script), strict=True)
        )
    probe.set_seed(seed)
    high, source = _upper(probe, max_steps, episodes)
    sources = [source] * k
    if high is None:
        return ReturnBounds(
            low, low + 1.0, low_d, low_d + 1.0, gamma, ["low + 1"] * k, **scripted_returns
        )
    # an upper bound the random policy already reaches (connectivity random agents never break): reaching
    # it scores 1, one raw unit below it 0, so that the objective neither zeroes the hypervolume
    # (reference point 0) nor hides a policy that does worse than random there
    flat = high - low < _MIN_SPAN
    low = np.where(flat, high - 1.0, low)
    low_d = np.where(flat, high - 1.0, low_d)
    sources = [
        f"{s}, reached at random: low = high - 1" if f else s
        for f, s in zip(flat, sources, strict=True)
    ]
    high_d = np.maximum(high, low_d + _MIN_SPAN)
    return ReturnBounds(low, high, low_d, high_d, gamma, sources, **scripted_returns)


def scripted_policy(env: EnvBase) -> Any | None:
    """The scripted controller of ``env``'s scenario (:meth:`Scenario.scripted_policy`), or None."""
    scenario = scenario_of(env)
    make = getattr(scenario, "scripted_policy", None)
    return None if make is None else make()
