"""Evaluation during training and of checkpoints: fixed-weight rollouts, the critic's front, metrics."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cimorl._utils import scenario_of
from cimorl.algorithms import Algorithm
from cimorl.metrics import front_from_values, pareto_metrics, reference_point
from cimorl.training.envs import EnvFactory
from cimorl.training.rollouts import evaluate_fixed_weights, same_start

__all__ = ["Evaluator", "worst_return"]

#: how far below the worst possible return the default reference point sits
_REF_MARGIN = 1e-3


def worst_return(env: Any, max_steps: int) -> np.ndarray | None:
    """The worst possible episode return ``[K]`` of a scenario env, or ``None`` if unbounded.

    Per-step reward lower bound (``Scenario.reward_bounds``) times the episode length.
    """
    scenario = scenario_of(env)
    if scenario is None:
        return None
    low = np.asarray(scenario.reward_bounds()[0], dtype=np.float64)
    return low * max_steps if np.isfinite(low).all() else None


class Evaluator:
    """Evaluates an algorithm the way every method is evaluated (Sec. VII).

    Deterministic rollouts with the weights fixed per evaluation weight (the first ``weights``
    points of ``w*``), every weight from the same ``episodes`` initial states, and the critic's
    front ``V_φ`` over all of ``w*`` at one initial state, pruned by k-means; Pareto metrics on
    one reference point for the whole run.

    Args:
        make_env: ``(num_envs, seed) -> env`` (untransformed).
        weights: ``[W, K]`` evaluation weights.
        max_steps: episode length.
        seed: env seed of every evaluation (they are comparable).
        episodes: initial states per weight.
        kmeans_clusters: pruning of the critic's front.
        rho: Tchebycheff augmentation of the expected utility.
        ref_point: the hypervolume reference ``[K]``; default: ``worst`` minus a margin, else
            below the first evaluation's returns. Fixed at the first evaluation.
        worst: the worst possible episode return ``[K]`` (:func:`worst_return`), if known.
        cluster_seed: k-means ``random_state``.
    """

    def __init__(
        self,
        make_env: EnvFactory,
        weights: torch.Tensor,
        *,
        max_steps: int,
        seed: int,
        episodes: int = 1,
        kmeans_clusters: int = 20,
        rho: float = 0.01,
        ref_point: Any = None,
        worst: np.ndarray | None = None,
        cluster_seed: int = 0,
    ) -> None:
        self.worst = worst
        self.make_env = make_env
        self.weights = weights
        self.max_steps, self.seed, self.episodes = max_steps, seed, episodes
        self.kmeans_clusters, self.rho, self.cluster_seed = kmeans_clusters, rho, cluster_seed
        self.ref_point = None if ref_point is None else np.asarray(ref_point, dtype=np.float64)

    def default_ref_point(self, returns: np.ndarray) -> np.ndarray:
        """The worst possible return minus a margin, else below ``returns`` ``[W, K]``."""
        if self.worst is not None:
            return self.worst - _REF_MARGIN
        return reference_point(returns)

    def metrics(self, returns: np.ndarray) -> dict[str, Any]:
        """Pareto metrics of per-weight returns on the run's reference point (also the EU origin)."""
        weights = self.weights.cpu().numpy()
        ref = self.ref_point
        return pareto_metrics(returns, weights, ref, reference=ref, rho=self.rho)

    @torch.no_grad()
    def rollout_returns(self, algorithm: Algorithm) -> np.ndarray:
        """``[W, K]`` team returns of the deterministic policy at each evaluation weight."""
        rollout = evaluate_fixed_weights(
            lambda n: self.make_env(n, self.seed),  # seeded: draws nothing from torch's RNG
            algorithm.eval_policy(),
            self.weights,
            self.max_steps,
            self.seed,
            episodes=self.episodes,
        )
        return rollout["returns"].cpu().numpy().astype(np.float64)

    @torch.no_grad()
    def critic_front(self, algorithm: Algorithm) -> np.ndarray | None:
        """``V_φ`` over all of w* at the evaluation env's initial states, pruned by k-means."""
        weights = algorithm.archive.weights
        env = self.make_env(weights.shape[0], self.seed)
        if not env.batch_size:
            return None
        td = same_start(env, env.reset(), 1)  # every w* from the same initial state
        values = algorithm.critic_values(td, weights).cpu().numpy()
        return front_from_values(values, self.kmeans_clusters, seed=self.cluster_seed)

    def evaluate(self, algorithm: Algorithm, *, iteration: int, frames: int) -> dict[str, Any]:
        """One evaluation: ``frames``, ``iteration``, ``returns`` [W, K], ``metrics``, ``critic_front``."""
        returns = self.rollout_returns(algorithm)
        if self.ref_point is None:  # fixed once: every evaluation of the run is comparable
            self.ref_point = self.default_ref_point(returns)
        result = {
            "frames": frames,
            "iteration": iteration,
            "returns": returns.tolist(),
            "metrics": self.metrics(returns),
        }
        critic = self.critic_front(algorithm)
        if critic is not None:
            result["critic_front"] = critic.tolist()
        return result
