"""Evaluation during training and of checkpoints: the paper's protocol, on normalised returns.

Two fronts per evaluation (Sec. VII), both measured on returns normalised per objective by the
run's :class:`~cimorl.training.bounds.ReturnBounds` (0 = the uniform-random policy, 1 = the
scenario's upper bound, which no policy reaches), measured on the evaluation's own starts:

* the **rollout front**: rollouts (the policy's mean action by default, or seeded samples) with
  the weights fixed to each evaluation weight
  (the first ``W`` points of ``w*``), every weight from the same initial states; undiscounted
  team returns (the headline metrics);
* the **critic front** (the paper's protocol): ``V_φ(z_0, w)`` over all of ``w*`` at one initial
  state, pruned by k-means; discounted values, so it is normalised with the discounted bounds
  and compared with the rollouts' discounted returns.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from cimorl.algorithms import Algorithm
from cimorl.metrics import front_from_values, pareto_metrics
from cimorl.training.bounds import ReturnBounds
from cimorl.training.envs import EnvFactory
from cimorl.training.rollouts import evaluate_fixed_weights, same_start

__all__ = ["FRONT_RESOLUTION", "Evaluator"]

#: critic values closer than this fraction of the random-to-upper-bound span count as one point
FRONT_RESOLUTION = 0.01


class Evaluator:
    """Evaluates an algorithm the way every method is evaluated (Sec. VII).

    Args:
        make_env: ``(num_envs, seed) -> env`` (untransformed).
        weights: ``[W, K]`` evaluation weights (the first points of ``w*``).
        bounds: the run's normalisation bounds.
        max_steps: episode length.
        seed: env seed of every evaluation (they are comparable).
        episodes: initial states per weight.
        kmeans_clusters: pruning of the critic's front.
        rho: Tchebycheff augmentation of the expected utility.
        gamma: the discount of the critic (and of the discounted rollout returns).
        ref_point: the hypervolume reference in normalised units, ``[K]`` or a scalar; default 0
            (the random policy: only what beats acting at random adds volume).
        cluster_seed: k-means ``random_state``.
        actions: ``"mean"`` (deterministic) or ``"sample"`` (seeded draws), see
            :func:`~cimorl.training.rollouts.evaluate_fixed_weights`.
    """

    def __init__(
        self,
        make_env: EnvFactory,
        weights: torch.Tensor,
        bounds: ReturnBounds,
        *,
        max_steps: int,
        seed: int,
        episodes: int = 1,
        kmeans_clusters: int = 20,
        rho: float = 0.01,
        gamma: float = 0.99,
        ref_point: Any = None,
        cluster_seed: int = 0,
        actions: str = "mean",
    ) -> None:
        self.make_env = make_env
        self.weights = weights
        self.bounds = bounds
        self.max_steps, self.seed, self.episodes = max_steps, seed, episodes
        self.kmeans_clusters, self.rho, self.gamma = kmeans_clusters, rho, gamma
        self.cluster_seed, self.actions = cluster_seed, actions
        k = weights.shape[-1]
        ref = np.zeros(k) if ref_point is None else np.asarray(ref_point, dtype=np.float64)
        self.ref_point = np.broadcast_to(ref, (k,)).astype(np.float64)

    def metrics(self, points: Any, *, discounted: bool = False) -> dict[str, Any]:
        """Pareto metrics of raw points ``[P, K]`` on the normalised scale (HV from ``ref_point``)."""
        weights = self.weights.cpu().numpy()
        m = pareto_metrics(
            points,
            weights,
            self.ref_point,
            self.bounds.pair(discounted=discounted),
            reference=np.zeros_like(self.ref_point),
            rho=self.rho,
        )
        m["units"] = ("discounted" if discounted else "undiscounted") + " returns, normalised"
        return m

    def _score(self, returns: torch.Tensor) -> torch.Tensor:
        """Raw returns ``[..., K]`` in the metrics' normalised units."""
        return torch.as_tensor(self.bounds.normalise(returns.double().cpu().numpy()))

    def rollout(self, policy: Callable, weights: torch.Tensor) -> dict[str, torch.Tensor]:
        """Fixed-weight rollouts of ``policy`` at ``weights`` from the evaluation's starts."""
        return evaluate_fixed_weights(
            lambda n: self.make_env(n, self.seed),  # seeded: draws nothing from torch's RNG
            policy,
            weights,
            self.max_steps,
            self.seed,
            episodes=self.episodes,
            gamma=self.gamma,
            actions=self.actions,
        )

    @torch.no_grad()
    def critic_front(self, algorithm: Algorithm) -> np.ndarray | None:
        """``V_φ`` over all of w* at the evaluation env's initial state, pruned by k-means."""
        weights = algorithm.archive.weights
        probe = self.make_env(1, self.seed)
        if not isinstance(probe.reset().get("state", None), TensorDictBase):
            return None  # no privileged state: the w* could not share one initial state
        env = self.make_env(weights.shape[0], self.seed)
        env.set_seed(self.seed)
        td = same_start(env, env.reset(), 1)  # every w* from the same initial state
        values = algorithm.critic_values(td, weights).cpu().numpy()
        low, high = self.bounds.pair(discounted=True)
        return front_from_values(
            values,
            self.kmeans_clusters,
            seed=self.cluster_seed,
            resolution=FRONT_RESOLUTION
            * (high - low),  # 1 % of random-to-upper-bound, per objective
        )

    def on_starts(self, episodes: int, bounds: ReturnBounds) -> Evaluator:
        """This evaluator on ``episodes`` starts per weight, normalised by ``bounds`` of those starts.

        The starts depend on the number of envs (``W * episodes``) and the seed, so ``bounds``
        must come from :func:`~cimorl.training.bounds.compute_bounds` with the same ``episodes``
        (and ``copies=W``).
        """
        other = copy.copy(self)
        other.episodes, other.bounds = int(episodes), bounds
        return other

    def evaluate(self, algorithm: Algorithm, *, iteration: int, frames: int) -> dict[str, Any]:
        """One evaluation.

        Returns:
            ``frames``, ``iteration``, ``episodes`` (starts per weight), ``returns`` and
            ``returns_discounted`` ``[W, K]`` (raw), ``normalised_returns`` ``[W, K]``,
            ``metrics`` (rollout front, undiscounted, normalised), ``metrics_discounted`` (the
            rollout front in the critic's units) and, for batched envs, ``critic_front`` (raw
            values) and ``critic_metrics``.
        """
        with torch.no_grad():
            rollout = algorithm.evaluation_rollout(self.rollout, self.weights, score=self._score)
        result = self._result(rollout, iteration=iteration, frames=frames)
        critic = self.critic_front(algorithm)
        if critic is not None:
            result["critic_front"] = critic.tolist()
            result["critic_metrics"] = self.metrics(critic, discounted=True)
        return result

    def evaluate_module(self, policy: Callable) -> dict[str, Any]:
        """One evaluation of a policy module that is no algorithm (a scripted controller).

        ``policy`` acts from the fixed weights (or ignores them); there is no critic front.
        Returns :meth:`evaluate`'s entries at iteration and frames 0, without the critic's.
        """
        with torch.no_grad():
            rollout = self.rollout(policy, self.weights)
        return self._result(rollout, iteration=0, frames=0)

    def _result(
        self, rollout: dict[str, torch.Tensor], *, iteration: int, frames: int
    ) -> dict[str, Any]:
        """The rollouts' returns and their metrics, raw and normalised."""
        returns = rollout["returns"].double().cpu().numpy()
        discounted = rollout["returns_discounted"].double().cpu().numpy()
        return {
            "frames": frames,
            "iteration": iteration,
            "episodes": self.episodes,
            "returns": returns.tolist(),
            "returns_discounted": discounted.tolist(),
            "normalised_returns": self.bounds.normalise(returns).tolist(),
            "metrics": self.metrics(returns),
            "metrics_discounted": self.metrics(discounted, discounted=True),
        }
